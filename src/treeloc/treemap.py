"""The tree map: one type for what a map holds, from mapping to localisation (paper 3.2-3.3).

A :class:`TreeMap` is what ``treeloc map`` builds and writes, what ``localise`` reads and matches
against, and what later commands extend: the trees (columnar, one per tree per row side, in
(row pass, index) order), the row passes (paths and slice profiles), the match likelihood, the
config the map was made with and its provenance. Files are read and written by
:mod:`treeloc.io.mapfile` (``read_map(path) -> TreeMap``, ``write_map(path, tree_map)``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from treeloc.config import TreelocConfig
from treeloc.likelihood import MatchLikelihood, default_match_likelihood
from treeloc.signatures import Signatures

if TYPE_CHECKING:
    from treeloc.pipeline import SurveyTrees

__all__ = ["ROW_COLUMNS", "TREE_COLUMNS", "RowSlices", "RowTable", "TreeMap", "TreeTable"]

#: the scalar columns of a :class:`TreeTable`, in file order
TREE_COLUMNS = ("tree_id", "row_id", "index", "x", "y", "width", "height", "volume", "n_points",
                "small", "time", "s_m", "slice_start", "slice_stop")  # fmt: skip
#: the columns of a :class:`RowTable`, in file order
ROW_COLUMNS = ("row_id", "t_start", "t_end", "heading", "gear", "line_offset_m", "n_trees",
               "x0", "y0", "x1", "y1", "length_m")  # fmt: skip
_INT_COLUMNS = frozenset({"tree_id", "row_id", "index", "n_points", "slice_start", "slice_stop",
                          "gear", "n_trees"})  # fmt: skip


def _dtype(name: str) -> type:
    if name == "small":
        return np.bool_
    return np.int64 if name in _INT_COLUMNS else np.float64


@dataclass(frozen=True)
class TreeTable:
    """Trees, columnar, in (row pass, index) order (paper 3.2).

    All arrays have shape (K,). ``x, y`` are trunk estimates: relative to the survey origin in a
    survey's own result (:class:`treeloc.pipeline.SurveyTrees`), absolute (map frame) in a
    :class:`TreeMap`. ``slice_start/stop`` are the half-open slice range of the tree within its
    pass; ``time`` the mean GPS time of its points.
    """

    tree_id: NDArray[np.int64]
    row_id: NDArray[np.int64]
    index: NDArray[np.int64]
    x: NDArray[np.float64]
    y: NDArray[np.float64]
    s_m: NDArray[np.float64]
    width: NDArray[np.float64]
    height: NDArray[np.float64]
    volume: NDArray[np.float64]
    n_points: NDArray[np.int64]
    small: NDArray[np.bool_]
    time: NDArray[np.float64]
    slice_start: NDArray[np.int64]
    slice_stop: NDArray[np.int64]
    height_signature: Signatures
    volume_signature: Signatures

    def __len__(self) -> int:
        return int(self.tree_id.shape[0])

    def column(self, name: str) -> NDArray[np.generic]:
        """One scalar column by name (one of :data:`TREE_COLUMNS`)."""
        if name not in TREE_COLUMNS:
            raise KeyError(name)
        return np.asarray(getattr(self, name))

    @classmethod
    def from_columns(
        cls, columns: Mapping[str, NDArray[np.generic]], height: Signatures, volume: Signatures
    ) -> TreeTable:
        """Build from scalar columns (every name of :data:`TREE_COLUMNS`) and the signatures."""
        cols: dict[str, Any] = {c: np.asarray(columns[c]).astype(_dtype(c)) for c in TREE_COLUMNS}
        return cls(**cols, height_signature=height, volume_signature=volume)

    def shifted(self, dx: float, dy: float) -> TreeTable:
        """The same trees with ``x + dx, y + dy`` (e.g. survey-relative to absolute)."""
        return dataclasses.replace(self, x=self.x + dx, y=self.y + dy)

    @property
    def row_starts(self) -> NDArray[np.int64]:
        """(R,) index of the first tree of each row pass (trees are contiguous per pass)."""
        r = self.row_id
        if r.size == 0:
            return np.empty(0, dtype=np.int64)
        return np.flatnonzero(np.concatenate([[True], r[1:] != r[:-1]])).astype(np.int64)


@dataclass(frozen=True)
class RowSlices:
    """A pass's slice profiles (paper 3.1): slice ``i`` covers ``s0_m + i * slice_width_m``."""

    s0_m: float
    slice_width_m: float
    height: NDArray[np.float64]
    volume: NDArray[np.float64]


@dataclass(frozen=True)
class RowTable:
    """Row passes, columnar, in ``row_id`` order (the fields of :data:`ROW_COLUMNS`).

    ``paths[k]`` is pass k's smoothed vehicle path (P, 2) in scanning order, in the same frame
    as the trees; ``slices`` maps a ``row_id`` to its :class:`RowSlices`.
    """

    row_id: NDArray[np.int64]
    t_start: NDArray[np.float64]
    t_end: NDArray[np.float64]
    heading: NDArray[np.float64]
    gear: NDArray[np.int64]
    line_offset_m: NDArray[np.float64]
    n_trees: NDArray[np.int64]
    x0: NDArray[np.float64]
    y0: NDArray[np.float64]
    x1: NDArray[np.float64]
    y1: NDArray[np.float64]
    length_m: NDArray[np.float64]
    paths: tuple[NDArray[np.float64], ...] = ()
    slices: Mapping[int, RowSlices] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.row_id.shape[0])

    def column(self, name: str) -> NDArray[np.generic]:
        """One column by name (one of :data:`ROW_COLUMNS`)."""
        if name not in ROW_COLUMNS:
            raise KeyError(name)
        return np.asarray(getattr(self, name))

    @classmethod
    def from_columns(
        cls,
        columns: Mapping[str, NDArray[np.generic]],
        paths: tuple[NDArray[np.float64], ...] = (),
        slices: Mapping[int, RowSlices] | None = None,
    ) -> RowTable:
        cols: dict[str, Any] = {c: np.asarray(columns[c]).astype(_dtype(c)) for c in ROW_COLUMNS}
        return cls(**cols, paths=tuple(paths), slices=dict(slices or {}))


@dataclass(frozen=True)
class TreeMap:
    """A tree map (module docstring). Coordinates are absolute, in the map's (survey) frame.

    Attributes
    ----------
    trees : TreeTable
        N trees, one per tree per row side; the localisation states (paper 3.3).
    rows : RowTable
        The row passes the trees were seen in.
    likelihood : MatchLikelihood
        L(d) used to match observations to these trees.
    config : TreelocConfig
        The settings the map was made with (a query is segmented the same way by default).
    provenance : dict
        JSON-serialisable: treeloc version, creation time, inputs with SHA-256, origin, ...
    crs : str or None
        CRS of the map frame (e.g. ``EPSG:32754``); None when unknown.
    """

    trees: TreeTable
    rows: RowTable
    likelihood: MatchLikelihood
    config: TreelocConfig = field(default_factory=TreelocConfig)
    provenance: Mapping[str, Any] = field(default_factory=dict)
    crs: str | None = None

    @property
    def n_trees(self) -> int:
        return len(self.trees)

    @property
    def row_starts(self) -> NDArray[np.int64]:
        """(R,) first tree of each row pass: the rows of the map HMM."""
        return self.trees.row_starts

    @property
    def height_signature(self) -> Signatures:
        return self.trees.height_signature

    def with_likelihood(self, likelihood: MatchLikelihood, **provenance: Any) -> TreeMap:
        """The same map with another match likelihood (and provenance entries added)."""
        return dataclasses.replace(
            self, likelihood=likelihood, provenance={**self.provenance, **provenance}
        )

    @classmethod
    def from_survey_trees(
        cls,
        result: SurveyTrees,
        provenance: Mapping[str, Any] | None = None,
        likelihood: MatchLikelihood | None = None,
        crs: str | None = None,
    ) -> TreeMap:
        """The map of a mapped survey: absolute coordinates, one row pass per processed pass."""
        origin = np.asarray(result.survey.origin, dtype=np.float64)
        trees = result.trees.shifted(origin[0], origin[1])
        passes = result.passes
        paths = tuple(p.row.path_xy + origin[:2] for p in passes)
        row_ids = np.array([p.row.row_id for p in passes], dtype=np.int64)
        counts = np.bincount(trees.row_id, minlength=int(row_ids.max(initial=-1)) + 1)
        rows = RowTable.from_columns(
            {
                "row_id": row_ids,
                "t_start": np.array([p.row.t_start for p in passes]),
                "t_end": np.array([p.row.t_end for p in passes]),
                "heading": np.array([p.row.heading for p in passes]),
                "gear": np.array([p.row.gear for p in passes], dtype=np.int64),
                "line_offset_m": np.array([p.line_offset_m for p in passes]),
                "n_trees": counts[row_ids] if row_ids.size else np.empty(0, np.int64),
                "x0": np.array([q[0, 0] for q in paths]),
                "y0": np.array([q[0, 1] for q in paths]),
                "x1": np.array([q[-1, 0] for q in paths]),
                "y1": np.array([q[-1, 1] for q in paths]),
                "length_m": np.array([p.row.length_m for p in passes]),
            },
            paths=paths,
            slices={
                p.row.row_id: RowSlices(
                    s0_m=float(p.features.s0_m),
                    slice_width_m=float(p.features.slice_width_m),
                    height=np.asarray(p.features.height, dtype=np.float64),
                    volume=np.asarray(p.features.volume, dtype=np.float64),
                )
                for p in passes
            },
        )
        return cls(
            trees=trees,
            rows=rows,
            likelihood=likelihood or default_match_likelihood(),
            config=result.config,
            provenance=dict(provenance or {}),
            crs=crs,
        )
