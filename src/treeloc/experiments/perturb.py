"""Segmented rows, map states, synthesised queries and injected segmentation errors (paper 4.4).

The localisation experiments consume *segmented row passes* (:class:`RowObservation`): the
slice heights and volumes of one pass (0.2 m slices), the half-open slice range of each
segmented tree, and the truth tree id of each. A map is a list of them (its trees, row by row,
are the HMM states); a query is a list of them in observation (time) order.

Two ways to obtain a query with known correct answers (paper 4.4, Table 3):

* :func:`synthesise_query`: perturb the map's own rows - every tree boundary moved by Gaussian
  noise (slices, rounded), Gaussian noise on every slice height, then segmentation errors;
* :func:`inject_segmentation_errors` on real (simulated-survey) query rows, then
  :func:`query_from_rows` which maps truth ids to map states.

Segmentation errors (paper 4.4): each tree, in order along its row, is hit with probability
``seg_error_prob`` by one error, the type drawn uniformly among

* merge: the tree and the next one in the row become one segment (the union of both slice
  ranges, including any slices between them); the next tree is consumed by the merge;
* split: the tree is cut in two at a uniformly random interior slice;
* detection: the tree is labelled gap (dropped).

(A merge therefore affects two trees: the fraction of trees affected is about
``seg_error_prob * 4 / 3``; a merge drawn for the last tree of a row becomes a split or a
detection.) Correctness (paper 4.4): both parts of a split tree are correct on the original
tree; a merged tree is correct on either original; a dropped tree is not an observation.
"""

from __future__ import annotations

from collections.abc import Hashable, Sequence
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np

from treeloc.signatures import Signatures

__all__ = [
    "MapStates",
    "Query",
    "RowObservation",
    "SegmentationError",
    "inject_segmentation_errors",
    "map_states",
    "query_from_rows",
    "synthesise_query",
    "synthetic_orchard_rows",
    "truth_state_lookup",
]


class SegmentationError(IntEnum):
    """The three injected segmentation error types (paper 4.4)."""

    MERGE = 0
    SPLIT = 1
    DETECTION = 2


@dataclass(frozen=True)
class RowObservation:
    """One row pass as segmented.

    Parameters
    ----------
    heights : (T,) float64
        Slice max heights above ground (m) of the whole pass, 0.2 m slices, scanning order.
    volumes : (T,) float64
        Slice volumes (m^3).
    starts, stops : (K,) int64
        Half-open slice range ``[starts[k], stops[k])`` of each tree, in observation order,
        non-overlapping and increasing.
    truth_ids : (K,) int64
        Truth tree id of each tree (-1 if none).
    row_key : hashable
        Which map row side the pass scans (a line seen from both sides is two keys).
    gear : int
        +1 driving forwards (the map's order), -1 reversing (mirrored order).
    alt_truth_ids : (K,) int64, optional
        A second acceptable truth id per tree (a merged tree), -1 if none. Default all -1.
    """

    heights: np.ndarray
    volumes: np.ndarray
    starts: np.ndarray
    stops: np.ndarray
    truth_ids: np.ndarray
    row_key: Hashable = 0
    gear: int = 1
    alt_truth_ids: np.ndarray | None = field(default=None)

    def __post_init__(self) -> None:
        h = np.ascontiguousarray(self.heights, dtype=np.float64).ravel()
        v = np.ascontiguousarray(self.volumes, dtype=np.float64).ravel()
        a = np.ascontiguousarray(self.starts, dtype=np.int64).ravel()
        b = np.ascontiguousarray(self.stops, dtype=np.int64).ravel()
        ids = np.ascontiguousarray(self.truth_ids, dtype=np.int64).ravel()
        alt = (
            np.full(ids.size, -1, dtype=np.int64)
            if self.alt_truth_ids is None
            else np.ascontiguousarray(self.alt_truth_ids, dtype=np.int64).ravel()
        )
        if h.shape != v.shape:
            raise ValueError("heights and volumes must both be (T,)")
        if not (a.shape == b.shape == ids.shape == alt.shape):
            raise ValueError("starts, stops, truth_ids and alt_truth_ids must all be (K,)")
        if a.size and (a.min() < 0 or b.max() > h.size or np.any(b <= a) or np.any(a[1:] < b[:-1])):
            raise ValueError("tree slice ranges must be non-empty, inside the pass and ordered")
        if self.gear not in (1, -1):
            raise ValueError("gear must be +1 or -1")
        for name, arr in (
            ("heights", h),
            ("volumes", v),
            ("starts", a),
            ("stops", b),
            ("truth_ids", ids),
            ("alt_truth_ids", alt),
        ):
            arr.flags.writeable = False
            object.__setattr__(self, name, arr)

    @property
    def n_trees(self) -> int:
        """K."""
        return int(self.starts.size)

    def height_signatures(self) -> Signatures:
        """The K height signatures ``heights[start:stop]``."""
        return Signatures.from_list(
            [self.heights[a:b] for a, b in zip(self.starts, self.stops, strict=True)]
        )

    def volume_signatures(self) -> Signatures:
        """The K volume signatures ``volumes[start:stop]``."""
        return Signatures.from_list(
            [self.volumes[a:b] for a, b in zip(self.starts, self.stops, strict=True)]
        )

    def acceptable_ids(self) -> np.ndarray:
        """(K, 2) int64: truth id and alternative truth id of each tree (-1 = none)."""
        alt = self.alt_truth_ids
        return np.stack(
            [self.truth_ids, np.full_like(self.truth_ids, -1) if alt is None else alt], axis=1
        )


@dataclass(frozen=True)
class MapStates:
    """The HMM states of a map: its rows' trees, row by row, in order.

    Parameters
    ----------
    rows : tuple of RowObservation
    heights, volumes : Signatures
        N state signatures.
    row_starts : (R,) int64
        First state of each row.
    truth_ids : (N,) int64
    row_index : (N,) int64
        Row of each state.
    """

    rows: tuple[RowObservation, ...]
    heights: Signatures
    volumes: Signatures
    row_starts: np.ndarray
    truth_ids: np.ndarray
    row_index: np.ndarray

    @property
    def n_states(self) -> int:
        """N."""
        return len(self.heights)

    def slice_states(self, row: int) -> np.ndarray:
        """(T_row,) int64: the state covering each slice of map row ``row`` (-1 in gaps)."""
        r = self.rows[row]
        out = np.full(r.heights.size, -1, dtype=np.int64)
        base = int(self.row_starts[row])
        for k, (a, b) in enumerate(zip(r.starts, r.stops, strict=True)):
            out[a:b] = base + k
        return out


def map_states(map_rows: Sequence[RowObservation]) -> MapStates:
    """Stack the map's rows into states (row by row, trees in row order)."""
    rows = tuple(map_rows)
    if not rows or any(r.n_trees == 0 for r in rows):
        raise ValueError("a map needs at least one row and every row at least one tree")
    counts = np.array([r.n_trees for r in rows], dtype=np.int64)
    row_starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
    return MapStates(
        rows=rows,
        heights=Signatures.concatenate([r.height_signatures() for r in rows]),
        volumes=Signatures.concatenate([r.volume_signatures() for r in rows]),
        row_starts=row_starts,
        truth_ids=np.concatenate([r.truth_ids for r in rows]),
        row_index=np.repeat(np.arange(len(rows), dtype=np.int64), counts),
    )


@dataclass(frozen=True)
class Query:
    """A query: observations in time order with their correct map states.

    Parameters
    ----------
    rows : tuple of RowObservation
        The (perturbed) query rows the observations come from, in time order.
    heights, volumes : Signatures
        T observed signatures (as scanned: mirrored for reverse-gear rows).
    correct_values : (C,) int64
    correct_offsets : (T+1,) int64
        Correct map states of observation t:
        ``correct_values[correct_offsets[t]:correct_offsets[t+1]]``
        (may be empty: a tree that is in no map row side, e.g. a false detection).
    gear : (T,) int8
        Gear of each observation's row.
    row_starts : (R,) int64
        First observation of each query row.
    """

    rows: tuple[RowObservation, ...]
    heights: Signatures
    volumes: Signatures
    correct_values: np.ndarray
    correct_offsets: np.ndarray
    gear: np.ndarray
    row_starts: np.ndarray

    @property
    def n_observations(self) -> int:
        """T."""
        return len(self.heights)

    def correct(self, t: int) -> np.ndarray:
        """Correct map states of observation t: (c_t,) int64."""
        return self.correct_values[self.correct_offsets[t] : self.correct_offsets[t + 1]]

    @property
    def scorable(self) -> np.ndarray:
        """(T,) bool: observations with at least one correct state."""
        return np.diff(self.correct_offsets) > 0

    def is_correct(self, states: np.ndarray) -> np.ndarray:
        """(T,) bool: ``states[t]`` is one of the correct states of observation t."""
        s = np.asarray(states, dtype=np.int64).ravel()
        if s.size != self.n_observations:
            raise ValueError("need one state per observation")
        counts = np.diff(self.correct_offsets)
        hit = np.repeat(s, counts) == self.correct_values
        out = np.zeros(s.size, dtype=bool)
        nz = counts > 0
        if hit.size:
            out[nz] = np.logical_or.reduceat(hit, self.correct_offsets[:-1][nz])
        return out

    def correct_ratio(self, states: np.ndarray) -> float:
        """Fraction of scorable observations matched to a correct state (paper 4.4)."""
        ok = self.scorable
        if not ok.any():
            return float("nan")
        return float(self.is_correct(states)[ok].mean())


def _assemble(rows: Sequence[RowObservation], correct_sets: list[np.ndarray]) -> Query:
    rows = tuple(rows)
    counts = np.array([r.n_trees for r in rows], dtype=np.int64)
    offsets = np.zeros(len(correct_sets) + 1, dtype=np.int64)
    np.cumsum([c.size for c in correct_sets], out=offsets[1:])
    values = (
        np.concatenate(correct_sets).astype(np.int64)
        if offsets[-1]
        else np.zeros(0, dtype=np.int64)
    )
    return Query(
        rows=rows,
        heights=Signatures.concatenate([r.height_signatures() for r in rows]),
        volumes=Signatures.concatenate([r.volume_signatures() for r in rows]),
        correct_values=values,
        correct_offsets=offsets,
        gear=np.repeat(np.array([r.gear for r in rows], dtype=np.int8), counts),
        row_starts=np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64),
    )


def truth_state_lookup(
    map_rows: Sequence[RowObservation],
) -> dict[tuple[Hashable, int], np.ndarray]:
    """Map ``(row_key, truth_id)`` to the map states holding that tree seen from that side.

    A state is correct for an observation iff its truth id is acceptable for the observation
    *and* it is on the same row side: a tree of a line seen from both sides is two states.
    Several states can share a key when the map's segmentation split a tree.
    """
    out: dict[tuple[Hashable, int], list[int]] = {}
    state = 0
    for r in map_rows:
        for tid in r.truth_ids:
            if tid >= 0:
                out.setdefault((r.row_key, int(tid)), []).append(state)
            state += 1
    return {k: np.array(v, dtype=np.int64) for k, v in out.items()}


def query_from_rows(
    map_rows: Sequence[RowObservation], query_rows: Sequence[RowObservation]
) -> Query:
    """Query from real (simulated-survey) query rows: correct states via truth ids and row side."""
    lookup = truth_state_lookup(map_rows)
    empty = np.zeros(0, dtype=np.int64)
    sets: list[np.ndarray] = []
    for r in query_rows:
        for ids in r.acceptable_ids():
            parts = [lookup.get((r.row_key, int(i)), empty) for i in ids if i >= 0]
            sets.append(np.unique(np.concatenate(parts)) if parts else empty)
    return _assemble(query_rows, sets)


# --- Segmentation errors ----------------------------------------------------------------------


def _segmentation_errors(
    starts: np.ndarray, stops: np.ndarray, ids: np.ndarray, rng: np.random.Generator, prob: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Apply merge / split / detection errors to one row's trees (module docstring).

    ``ids`` (K, 2) acceptable ids per tree -> new (K',) starts, stops and (K', 2) ids.
    """
    if not 0.0 <= prob <= 1.0:
        raise ValueError("seg_error_prob must be in [0, 1]")
    k = starts.size
    hit = rng.random(k) < prob
    kind = rng.integers(0, 3, size=k)
    alt_kind = rng.integers(1, 3, size=k)  # split or detection when a merge has no partner
    cut_u = rng.random(k)
    new_a: list[int] = []
    new_b: list[int] = []
    new_ids: list[tuple[int, int]] = []
    i = 0
    while i < k:
        a, b = int(starts[i]), int(stops[i])
        if not hit[i]:
            new_a.append(a)
            new_b.append(b)
            new_ids.append((int(ids[i, 0]), int(ids[i, 1])))
            i += 1
            continue
        err = SegmentationError(int(kind[i]))
        if err is SegmentationError.MERGE and i + 1 >= k:
            err = SegmentationError(int(alt_kind[i]))
        if err is SegmentationError.MERGE:
            first = next((x for x in ids[i] if x >= 0), -1)
            second = next((x for x in ids[i + 1] if x >= 0), -1)
            new_a.append(a)
            new_b.append(int(stops[i + 1]))
            new_ids.append((int(first), int(second)))
            i += 2
            continue
        if err is SegmentationError.SPLIT and b - a >= 2:
            cut = a + 1 + int(cut_u[i] * (b - a - 1))  # interior slice in [a+1, b-1]
            pair = (int(ids[i, 0]), int(ids[i, 1]))
            new_a += [a, cut]
            new_b += [cut, b]
            new_ids += [pair, pair]
        elif err is SegmentationError.SPLIT:
            new_a.append(a)
            new_b.append(b)
            new_ids.append((int(ids[i, 0]), int(ids[i, 1])))
        # DETECTION: the tree is labelled gap and is not an observation
        i += 1
    return (
        np.array(new_a, dtype=np.int64),
        np.array(new_b, dtype=np.int64),
        np.array(new_ids, dtype=np.int64).reshape(-1, 2),
    )


def inject_segmentation_errors(
    query_rows: Sequence[RowObservation], rng: np.random.Generator, seg_error_prob: float
) -> list[RowObservation]:
    """Merge / split / detection errors on real query rows, at slice level (paper 4.4).

    Parameters
    ----------
    query_rows : sequence of RowObservation
        Segmented query passes with truth ids.
    rng : numpy Generator
    seg_error_prob : float
        Probability that an error starts at a tree (module docstring).

    Returns
    -------
    list of RowObservation
        Same passes and slices; new tree ranges. A merged tree carries both originals'
        truth ids (``truth_ids``, ``alt_truth_ids``); split parts carry the original's.
        Pass the result to :func:`query_from_rows`.
    """
    out = []
    for r in query_rows:
        a, b, ids = _segmentation_errors(r.starts, r.stops, r.acceptable_ids(), rng, seg_error_prob)
        out.append(
            RowObservation(r.heights, r.volumes, a, b, ids[:, 0], r.row_key, r.gear, ids[:, 1])
        )
    return out


# --- Synthesised queries ----------------------------------------------------------------------


def _jitter_boundaries(
    starts: np.ndarray,
    stops: np.ndarray,
    n_slices: int,
    std: float,
    rng: np.random.Generator,
    min_length: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Move every boundary by round(N(0, std)) slices; a boundary shared by touching trees
    moves both; keep ranges ordered, non-overlapping, >= min_length and inside the pass."""
    k = starts.size
    e_start = (
        np.rint(rng.normal(0.0, std, size=k)).astype(np.int64) if std > 0 else np.zeros(k, np.int64)
    )
    e_stop = (
        np.rint(rng.normal(0.0, std, size=k)).astype(np.int64) if std > 0 else np.zeros(k, np.int64)
    )
    touching = np.flatnonzero(stops[:-1] == starts[1:])
    e_start[touching + 1] = e_stop[touching]
    a = starts + e_start
    b = stops + e_stop
    lo = 0
    for i in range(k):
        a[i] = min(max(a[i], lo), n_slices - min_length)
        b[i] = min(max(b[i], a[i] + min_length), n_slices)
        lo = b[i]
    if k and b[-1] - a[-1] < min_length:
        raise ValueError("row too short for its trees after boundary noise")
    return a, b


def synthesise_query(
    map_rows: Sequence[RowObservation],
    rng: np.random.Generator,
    height_std_m: float = 0.25,
    boundary_std_slices: float = 1.0,
    seg_error_prob: float = 0.05,
    volume_std_m3: float = 0.0,
    reverse_prob: float = 0.0,
    shuffle_rows: bool = False,
    min_length_slices: int = 1,
) -> Query:
    """A synthesised query from the map's own rows (paper 4.4, Table 3).

    Per row: every tree boundary moved by Gaussian noise (std ``boundary_std_slices``, rounded
    to slices; a boundary shared by touching trees moves both), Gaussian noise of std
    ``height_std_m`` on every slice height (clipped at 0), then segmentation errors with total
    probability ``seg_error_prob`` per tree (module docstring).

    Parameters
    ----------
    map_rows : sequence of RowObservation
        The map (its states are the trees, row by row).
    rng : numpy Generator
    height_std_m, boundary_std_slices, seg_error_prob : float
        The Table 3 parameters (paper's real levels: 0.25 m, 1.0 slice, 0.05).
    volume_std_m3 : float
        Gaussian noise on slice volumes (the paper perturbs heights only).
    reverse_prob : float
        Probability that a row is driven in reverse (gear -1: trees in mirrored order, each
        signature mirrored).
    shuffle_rows : bool
        Visit the rows in random order (else map order).
    min_length_slices : int
        Shortest tree after boundary noise.

    Returns
    -------
    Query
        Correct sets hold map state indices: the original tree (split parts too), both
        originals of a merge.
    """
    states = map_states(map_rows)
    order = rng.permutation(len(states.rows)) if shuffle_rows else np.arange(len(states.rows))
    rows: list[RowObservation] = []
    sets: list[np.ndarray] = []
    for r_idx in order:
        r = states.rows[int(r_idx)]
        base = int(states.row_starts[r_idx])
        t = r.heights.size
        a, b = _jitter_boundaries(r.starts, r.stops, t, boundary_std_slices, rng, min_length_slices)
        h = r.heights + (rng.normal(0.0, height_std_m, size=t) if height_std_m > 0 else 0.0)
        v = r.volumes + (rng.normal(0.0, volume_std_m3, size=t) if volume_std_m3 > 0 else 0.0)
        h = np.clip(h, 0.0, None)
        v = np.clip(v, 0.0, None)
        ids = np.stack([base + np.arange(r.n_trees), np.full(r.n_trees, -1)], axis=1).astype(
            np.int64
        )
        a, b, ids = _segmentation_errors(a, b, ids, rng, seg_error_prob)
        gear = -1 if rng.random() < reverse_prob else 1
        if gear < 0:
            h, v = h[::-1].copy(), v[::-1].copy()
            a, b = t - b[::-1], t - a[::-1]
            ids = ids[::-1]
        rows.append(RowObservation(h, v, a, b, ids[:, 0], r.row_key, gear, ids[:, 1]))
        sets.extend(np.unique(p[p >= 0]) for p in ids)
    return _assemble(rows, sets)


# --- A small synthetic orchard (tests and quick runs) -----------------------------------------


def synthetic_orchard_rows(
    rng: np.random.Generator,
    n_rows: int = 4,
    trees_per_row: tuple[int, int] = (20, 50),
    length_slices: tuple[int, int] = (18, 32),
    height_m: tuple[float, float] = (3.0, 7.0),
    gap_prob: float = 0.15,
    gap_slices: tuple[int, int] = (4, 15),
) -> list[RowObservation]:
    """Synthetic map rows: smooth random tree height profiles, mostly touching neighbours.

    Each tree is ``L`` slices (uniform in ``length_slices``) with a height profile that is a
    sum of 2-4 Gaussian bumps scaled to a top uniform in ``height_m`` (at least 35 % of the
    top everywhere inside the crown); with probability ``gap_prob`` a gap of near-zero height
    follows a tree, else the next tree touches it. Slice volume = 0.2 m * height * a smooth
    canopy depth of 1.5-3 m. Truth ids are unique across the map; ``row_key`` = row index.
    """
    rows = []
    next_id = 0
    for r in range(n_rows):
        k = int(rng.integers(trees_per_row[0], trees_per_row[1] + 1))
        pieces_h: list[np.ndarray] = [rng.uniform(0.0, 0.2, size=int(rng.integers(*gap_slices)))]
        starts, stops = [], []
        pos = pieces_h[0].size
        for _ in range(k):
            n = int(rng.integers(length_slices[0], length_slices[1] + 1))
            x = np.linspace(-1.0, 1.0, n)
            shape = np.zeros(n)
            for _ in range(int(rng.integers(2, 5))):
                c = rng.uniform(-0.6, 0.6)
                w = rng.uniform(0.15, 0.5)
                shape += rng.uniform(0.5, 1.0) * np.exp(-0.5 * ((x - c) / w) ** 2)
            top = rng.uniform(*height_m)
            prof = np.maximum(top * shape / shape.max(), 0.35 * top)
            pieces_h.append(prof)
            starts.append(pos)
            stops.append(pos + n)
            pos += n
            if rng.random() < gap_prob:
                g = rng.uniform(0.0, 0.2, size=int(rng.integers(*gap_slices)))
                pieces_h.append(g)
                pos += g.size
        tail = rng.uniform(0.0, 0.2, size=int(rng.integers(*gap_slices)))
        pieces_h.append(tail)
        heights = np.concatenate(pieces_h)
        depth = 2.25 + 0.75 * np.sin(np.cumsum(rng.normal(0.0, 0.15, size=heights.size)))
        volumes = 0.2 * heights * depth
        rows.append(
            RowObservation(
                heights,
                volumes,
                np.array(starts),
                np.array(stops),
                np.arange(next_id, next_id + k),
                row_key=r,
                gear=1,
            )
        )
        next_id += k
    return rows
