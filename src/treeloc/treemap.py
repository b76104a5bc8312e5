"""The tree map: one type for what a map holds, from mapping to localisation (paper 3.2-3.3).

A :class:`TreeMap` is what ``treeloc map`` builds and writes, what ``localise`` reads and matches
against, and what later commands extend: the trees (columnar, one per tree per row side, in
(row pass, index) order), the row passes (paths and slice profiles), the match likelihood, the
config the map was made with and its provenance. Files are read and written by
:mod:`treeloc.io.mapfile` (``read_map(path) -> TreeMap``, ``write_map(path, tree_map)``).

The inventory (ours): the per-side trees are associated into *plants*, one per physical tree
(:mod:`treeloc.plants`); every survey that observed the map's trees is a row of ``surveys``
(survey 0 is the mapping survey) and each observation of a per-side tree is a row of
``history``. ``tree_id`` names a per-side tree (a localisation state), ``plant_id`` a plant;
neither is ever reused or renumbered. The trees are held in localisation-state order,
(row pass, position along it), independently of their ids.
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
from treeloc.plants import LineTable, PlantTable, associate_plants
from treeloc.signatures import Signatures

if TYPE_CHECKING:
    from treeloc.pipeline import SurveyTrees

__all__ = [
    "HISTORY_COLUMNS",
    "ROW_COLUMNS",
    "SURVEY_COLUMNS",
    "TREE_COLUMNS",
    "HistoryTable",
    "RowSlices",
    "RowTable",
    "SurveyTable",
    "TreeMap",
    "TreeTable",
]

#: the scalar columns of a :class:`TreeTable`, in file order
TREE_COLUMNS = (
    "tree_id",
    "row_id",
    "index",
    "x",
    "y",
    "width",
    "height",
    "volume",
    "n_points",
    "small",
    "time",
    "s_m",
    "slice_start",
    "slice_stop",
)
#: the columns of a :class:`RowTable`, in file order
ROW_COLUMNS = (
    "row_id",
    "t_start",
    "t_end",
    "heading",
    "gear",
    "line_offset_m",
    "n_trees",
    "x0",
    "y0",
    "x1",
    "y1",
    "length_m",
)
_INT_COLUMNS = frozenset(
    {"tree_id", "row_id", "index", "n_points", "slice_start", "slice_stop", "gear", "n_trees"}
)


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
    plant_id: NDArray[np.int64] = field(default_factory=lambda: np.empty(0, np.int64))
    """(K,) the plant of each tree in a map; -1 where none is assigned (a query's trees)."""

    def __post_init__(self) -> None:
        plant = np.asarray(self.plant_id, dtype=np.int64)
        k = self.tree_id.shape[0]
        object.__setattr__(
            self, "plant_id", np.full(k, -1, np.int64) if plant.size == 0 and k else plant
        )

    def __len__(self) -> int:
        return int(self.tree_id.shape[0])

    def column(self, name: str) -> NDArray[np.generic]:
        """One scalar column by name (one of :data:`TREE_COLUMNS`, or ``plant_id``)."""
        if name not in TREE_COLUMNS and name != "plant_id":
            raise KeyError(name)
        return np.asarray(getattr(self, name))

    @classmethod
    def from_columns(
        cls, columns: Mapping[str, NDArray[np.generic]], height: Signatures, volume: Signatures
    ) -> TreeTable:
        """Build from scalar columns (every name of :data:`TREE_COLUMNS`, optionally
        ``plant_id``) and the signatures."""
        cols: dict[str, Any] = {c: np.asarray(columns[c]).astype(_dtype(c)) for c in TREE_COLUMNS}
        plant = columns.get("plant_id")
        if plant is not None:
            cols["plant_id"] = np.asarray(plant, dtype=np.int64)
        return cls(**cols, height_signature=height, volume_signature=volume)

    def with_plants(self, plant_id: NDArray[np.int64]) -> TreeTable:
        """The same trees with their plant ids (K,)."""
        return dataclasses.replace(self, plant_id=np.asarray(plant_id, dtype=np.int64))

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
    line_id: NDArray[np.int64] = field(default_factory=lambda: np.empty(0, np.int64))
    """(R,) the line of trees each pass scanned (a map's; -1 unknown)."""
    line_side: NDArray[np.int64] = field(default_factory=lambda: np.empty(0, np.int64))
    """(R,) the side of its line's axis the pass's vehicle path lies on (+1 / -1; 0 unknown)."""

    def __post_init__(self) -> None:
        r = self.row_id.shape[0]
        for name, fill in (("line_id", -1), ("line_side", 0)):
            v = np.asarray(getattr(self, name), dtype=np.int64)
            object.__setattr__(self, name, np.full(r, fill, np.int64) if v.size == 0 and r else v)

    def __len__(self) -> int:
        return int(self.row_id.shape[0])

    def column(self, name: str) -> NDArray[np.generic]:
        """One column by name (one of :data:`ROW_COLUMNS`, ``line_id``, ``line_side``)."""
        if name not in ROW_COLUMNS and name not in ("line_id", "line_side"):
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
        for c in ("line_id", "line_side"):
            if columns.get(c) is not None:
                cols[c] = np.asarray(columns[c], dtype=np.int64)
        return cls(**cols, paths=tuple(paths), slices=dict(slices or {}))

    def with_lines(self, line_id: NDArray[np.int64], line_side: NDArray[np.int64]) -> RowTable:
        """The same passes with their lines and sides (R,) each."""
        return dataclasses.replace(
            self, line_id=np.asarray(line_id), line_side=np.asarray(line_side)
        )


#: the columns of a :class:`HistoryTable`, in file order
HISTORY_COLUMNS = (
    "plant_id",
    "survey_id",
    "tree_id",
    "time",
    "height",
    "width",
    "volume",
    "probability",
    "x",
    "y",
)
_HISTORY_INT = frozenset({"plant_id", "survey_id", "tree_id"})


@dataclass(frozen=True)
class HistoryTable:
    """Observations of the map's trees, columnar (H,) each: one row per observed per-side tree.

    ``survey_id`` the survey (0: the mapping survey); ``tree_id`` the per-side tree it was
    matched to and ``plant_id`` its plant; ``time`` the observation's mean point time on its
    survey's clock (s); ``height`` (m), ``width`` (m), ``volume`` (m^3) as observed;
    ``probability`` the match's posterior (1 for the mapping survey); ``x, y`` the observed
    trunk in the map's frame (m).
    """

    plant_id: NDArray[np.int64]
    survey_id: NDArray[np.int64]
    tree_id: NDArray[np.int64]
    time: NDArray[np.float64]
    height: NDArray[np.float64]
    width: NDArray[np.float64]
    volume: NDArray[np.float64]
    probability: NDArray[np.float64]
    x: NDArray[np.float64]
    y: NDArray[np.float64]

    def __len__(self) -> int:
        return int(self.plant_id.shape[0])

    def column(self, name: str) -> NDArray[np.generic]:
        if name not in HISTORY_COLUMNS:
            raise KeyError(name)
        return np.asarray(getattr(self, name))

    @classmethod
    def from_columns(cls, columns: Mapping[str, NDArray[np.generic]]) -> HistoryTable:
        cols: dict[str, Any] = {
            c: np.asarray(columns[c]).astype(np.int64 if c in _HISTORY_INT else np.float64)
            for c in HISTORY_COLUMNS
        }
        return cls(**cols)

    @classmethod
    def empty(cls) -> HistoryTable:
        return cls.from_columns({c: np.empty(0) for c in HISTORY_COLUMNS})

    @classmethod
    def concatenate(cls, parts: list[HistoryTable]) -> HistoryTable:
        return cls.from_columns(
            {c: np.concatenate([p.column(c) for p in parts]) for c in HISTORY_COLUMNS}
        )


#: the columns of a :class:`SurveyTable`, in file order
SURVEY_COLUMNS = (
    "survey_id",
    "kind",
    "recorded_utc",
    "fingerprint",
    "inputs",
    "n_observed",
    "n_recorded",
    "n_new",
    "n_missing",
    "forced",
    "time_start",
    "time_end",
)
_SURVEY_INT = frozenset({"survey_id", "n_observed", "n_recorded", "n_new", "n_missing"})
_SURVEY_STR = frozenset({"kind", "recorded_utc", "fingerprint", "inputs"})


@dataclass(frozen=True)
class SurveyTable:
    """The surveys recorded in a map, columnar (S,) each, in ``survey_id`` (recording) order.

    ``kind`` ``map`` (survey 0) or ``update``; ``recorded_utc`` ISO 8601; ``fingerprint`` the
    SHA-256 over the survey files' checksums (a survey recorded twice has the same one);
    ``inputs`` JSON list of ``{path, sha256}``; counts of observed trees, history rows, new
    plants and plants found missing; ``forced`` recorded again with ``--force``;
    ``time_start``/``time_end`` the survey's time span on its own clock (s).
    """

    survey_id: NDArray[np.int64]
    kind: NDArray[np.str_]
    recorded_utc: NDArray[np.str_]
    fingerprint: NDArray[np.str_]
    inputs: NDArray[np.str_]
    n_observed: NDArray[np.int64]
    n_recorded: NDArray[np.int64]
    n_new: NDArray[np.int64]
    n_missing: NDArray[np.int64]
    forced: NDArray[np.bool_]
    time_start: NDArray[np.float64]
    time_end: NDArray[np.float64]

    def __len__(self) -> int:
        return int(self.survey_id.shape[0])

    def column(self, name: str) -> NDArray[np.generic]:
        if name not in SURVEY_COLUMNS:
            raise KeyError(name)
        return np.asarray(getattr(self, name))

    @classmethod
    def from_columns(cls, columns: Mapping[str, NDArray[np.generic] | list[object]]) -> SurveyTable:
        def typed(c: str) -> NDArray[np.generic]:
            a = np.asarray(columns[c])
            if c in _SURVEY_STR:
                return np.array(["" if v is None else str(v) for v in a.tolist()], dtype=str)
            if c == "forced":
                return a.astype(bool)
            return a.astype(np.int64 if c in _SURVEY_INT else np.float64)

        return cls(**{c: typed(c) for c in SURVEY_COLUMNS})  # type: ignore[arg-type]

    @classmethod
    def empty(cls) -> SurveyTable:
        return cls.from_columns({c: np.empty(0) for c in SURVEY_COLUMNS})

    def row(self, k: int) -> dict[str, object]:
        """Survey ``k`` (a position) as a dict of Python values."""
        return {c: np.asarray(getattr(self, c))[k].item() for c in SURVEY_COLUMNS}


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
    plants : PlantTable
        One per physical tree (``trees.plant_id`` links the per-side trees to them).
    lines : LineTable
        The lines of trees (``rows.line_id``, ``plants.line_id``).
    surveys : SurveyTable
        The surveys recorded (survey 0: the mapping survey).
    history : HistoryTable or None
        Every recorded observation; None when read without it (``read_map(history=False)``).
    """

    trees: TreeTable
    rows: RowTable
    likelihood: MatchLikelihood
    config: TreelocConfig = field(default_factory=TreelocConfig)
    provenance: Mapping[str, Any] = field(default_factory=dict)
    crs: str | None = None
    plants: PlantTable = field(default_factory=PlantTable.empty)
    lines: LineTable = field(default_factory=LineTable.empty)
    surveys: SurveyTable = field(default_factory=SurveyTable.empty)
    history: HistoryTable | None = field(default_factory=HistoryTable.empty)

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

    @property
    def n_plants(self) -> int:
        return len(self.plants)

    def with_plants(self) -> TreeMap:
        """The same map with its plants (and lines) associated afresh from its per-side trees
        (:func:`treeloc.plants.associate_plants`); survey 0 of the history is their mapping."""
        assoc = associate_plants(self.trees, self.rows, self.config.inventory)
        trees = self.trees.with_plants(assoc.plant_of_tree)
        rows = self.rows.with_lines(assoc.line_of_row, assoc.side_of_row)
        t = trees
        history = HistoryTable.from_columns(
            {
                "plant_id": t.plant_id,
                "survey_id": np.zeros(len(t)),
                "tree_id": t.tree_id,
                "time": t.time,
                "height": t.height,
                "width": t.width,
                "volume": t.volume,
                "probability": np.ones(len(t)),
                "x": t.x,
                "y": t.y,
            }
        )
        return dataclasses.replace(
            self, trees=trees, rows=rows, plants=assoc.plants, lines=assoc.lines, history=history
        )

    @classmethod
    def from_survey_trees(
        cls,
        result: SurveyTrees,
        provenance: Mapping[str, Any] | None = None,
        likelihood: MatchLikelihood | None = None,
        crs: str | None = None,
        survey: Mapping[str, Any] | None = None,
    ) -> TreeMap:
        """The map of a mapped survey: absolute coordinates, one row pass per processed pass,
        the per-side trees associated into plants, the survey recorded as survey 0.

        ``survey`` holds the mapping survey's ``recorded_utc``, ``fingerprint`` and ``inputs``
        (JSON) for the surveys table (see :class:`SurveyTable`); empty strings when not given.
        """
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
        info = dict(survey or {})
        t = trees
        surveys = SurveyTable.from_columns(
            {
                "survey_id": [0],
                "kind": ["map"],
                "recorded_utc": [str(info.get("recorded_utc", ""))],
                "fingerprint": [str(info.get("fingerprint", ""))],
                "inputs": [str(info.get("inputs", "[]"))],
                "n_observed": [len(t)],
                "n_recorded": [len(t)],
                "n_new": [0],
                "n_missing": [0],
                "forced": [False],
                "time_start": [float(rows.t_start.min()) if len(rows) else np.nan],
                "time_end": [float(rows.t_end.max()) if len(rows) else np.nan],
            }
        )
        return cls(
            trees=trees,
            rows=rows,
            likelihood=likelihood or default_match_likelihood(),
            config=result.config,
            provenance=dict(provenance or {}),
            crs=crs,
            surveys=surveys,
        ).with_plants()
