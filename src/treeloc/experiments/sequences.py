"""Exhaustive sequence matching (paper 4.3, Table 2) and a DTW baseline (Milford 2012 style).

Exhaustive sequence matching: every contiguous sequence of N query trees (inside one query
row) is compared with every contiguous sequence of N map trees inside one map row, by the sum
of the individual descriptor differences; the query sequence is matched to the cheapest map
sequence, and is correct when all N of its trees land on a correct state. A reverse-gear query
row is compared with the map rows in mirrored order (map tree ``j - k`` for query tree
``t + k``, signatures mirrored).

Vectorised: one (T x M) difference matrix per descriptor (the parallel Eq. 2 kernel), then
the cost of every (query window, map window) pair from cumulative sums along the diagonals:
O(T M) per length, independent of N.

DTW baseline: the query window's slice-height profile - by default its trees' signatures
concatenated (what segmentation delivers), optionally the raw pass from its first tree's
first slice to its last tree's last slice, gaps included - is aligned by subsequence DTW
against the map's rows in the same form (signatures concatenated per row, or raw passes),
all rows in one series (rows separated by a sentinel slice no path can cross); each
query tree is assigned the map tree covering most of the map slices its slices were aligned
to. Two implementations of the same recurrence (``dtaidistance``'s: squared differences,
penalty squared on non-diagonal steps, free start and end in the series): dtaidistance's C
code, and a numba kernel with a compact backtrack (the default; identical results, tested).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from enum import StrEnum

import numba
import numpy as np

from treeloc.experiments.perturb import (
    MapStates,
    Query,
    RowObservation,
    map_states,
    query_from_rows,
)
from treeloc.likelihood import DifferenceScale, scale_differences
from treeloc.signatures import (
    Descriptor,
    Signatures,
    scalar_descriptor,
    signature_difference_many_vs_many,
)

__all__ = [
    "PAPER_TABLE2",
    "DtwBackend",
    "DtwProfile",
    "SequenceMatches",
    "difference_matrix",
    "dtw_per_observation",
    "dtw_sequence_matching",
    "exhaustive_sequence_matching",
    "format_table2",
    "match_windows",
    "sequence_per_observation",
    "subsequence_dtw",
    "table2",
]

TABLE2_LENGTHS = (1, 3, 5, 10, 20)

#: Table 2 of the paper: correct match ratio (%) by descriptor and sequence length.
PAPER_TABLE2: dict[Descriptor, dict[int, float]] = {
    Descriptor.TOTAL_VOLUME: {1: 3.46, 3: 34.03, 5: 63.16, 10: 85.32, 20: 99.57},
    Descriptor.MAX_HEIGHT: {1: 5.48, 3: 44.48, 5: 69.97, 10: 88.40, 20: 97.85},
    Descriptor.VOLUME_SIGNATURE: {1: 65.71, 3: 92.54, 5: 97.83, 10: 100.0, 20: 100.0},
    Descriptor.HEIGHT_SIGNATURE: {1: 74.64, 3: 98.21, 5: 99.69, 10: 100.0, 20: 100.0},
}


def _as_query(map_rows: Sequence[RowObservation], query: Sequence[RowObservation] | Query) -> Query:
    return query if isinstance(query, Query) else query_from_rows(map_rows, query)


def difference_matrix(
    descriptor: Descriptor,
    obs_heights: Signatures,
    obs_volumes: Signatures,
    map_heights: Signatures,
    map_volumes: Signatures,
    scale: DifferenceScale = DifferenceScale.RAW,
) -> np.ndarray:
    """(T, M) descriptor differences between every observation and every map tree.

    Signature descriptors: Eq. 2 (scaled by ``scale``; RAW is the paper's). Scalar
    descriptors: ``|f(obs) - f(map)|`` with f = max height or total volume.
    """
    descriptor = Descriptor(descriptor)
    obs = obs_volumes if descriptor.uses_volume else obs_heights
    ref = map_volumes if descriptor.uses_volume else map_heights
    if descriptor.is_scalar:
        return np.abs(
            scalar_descriptor(descriptor, obs)[:, None]
            - scalar_descriptor(descriptor, ref)[None, :]
        )
    raw = signature_difference_many_vs_many(obs, ref)
    return scale_differences(raw, obs.lengths[:, None], ref.lengths[None, :], scale)


@dataclass(frozen=True)
class SequenceMatches:
    """Best map window of every query window of one length.

    Parameters
    ----------
    length : int
        N.
    window_start : (W,) int64
        First observation of each query window (windows lie inside one query row).
    map_start : (W,) int64
        Map state matched to the window's first observation (-1 if no map window fits).
    step : (W,) int64
        +1 (map order) or -1 (mirrored order: observation ``t + k`` -> state ``map_start - k``).
    cost : (W,) float64
        Sum of the N differences of the best match.
    """

    length: int
    window_start: np.ndarray
    map_start: np.ndarray
    step: np.ndarray
    cost: np.ndarray

    def states(self) -> np.ndarray:
        """(W, N) matched map state of each window's observations."""
        k = np.arange(self.length)
        return self.map_start[:, None] + self.step[:, None] * k[None, :]


def _window_costs(d: np.ndarray, row_of: np.ndarray, length: int) -> np.ndarray:
    """cost[t, j] = sum_k d[t + k, j + k] for windows inside one map row (inf elsewhere).

    d : (T, M) for one query row; row_of : (M,) map row of each column. -> (T-N+1, M).
    """
    n_t, m = d.shape
    p = np.zeros((n_t + 1, m + 1))
    for t in range(n_t):  # cumulative sums along the diagonals
        p[t + 1, 1:] = p[t, :-1] + d[t]
    cost = np.full((n_t - length + 1, m), np.inf)
    if m >= length:
        valid = row_of[: m - length + 1] == row_of[length - 1 :]
        c = p[length:, length:] - p[: n_t - length + 1, : m - length + 1]
        cost[:, : m - length + 1] = np.where(valid[None, :], c, np.inf)
    return cost


def match_windows(d: np.ndarray, query: Query, states: MapStates, length: int) -> SequenceMatches:
    """Best map window for every length-``length`` window of every query row.

    Parameters
    ----------
    d : (T, M) float
        Differences between observations and map trees (:func:`difference_matrix`), computed
        on the signatures *as observed*; for a reverse-gear row the mirrored comparison
        ``d(obs, mirror(map))`` equals ``d(mirror(obs), map)`` and is recomputed here only
        when the row has reverse gear (see :func:`exhaustive_sequence_matching`, which passes
        ``d_mirrored``).
    query : Query
    states : MapStates
    length : int

    Returns
    -------
    SequenceMatches
    """
    return _match_windows(d, None, query, states, length)


def _match_windows(
    d: np.ndarray, d_mirrored: np.ndarray | None, query: Query, states: MapStates, length: int
) -> SequenceMatches:
    m = states.n_states
    row_of = states.row_index
    bounds = np.append(query.row_starts, query.n_observations)
    ws, ms, st, cs = [], [], [], []
    for r in range(bounds.size - 1):
        lo, hi = int(bounds[r]), int(bounds[r + 1])
        if hi - lo < length:
            continue
        reverse = query.gear[lo] < 0
        if reverse:
            if d_mirrored is None:
                raise ValueError("a reverse-gear query row needs the mirrored differences")
            # flip the map: window at flipped column j covers states M-1-j, M-2-j, ...
            cost = _window_costs(d_mirrored[lo:hi, ::-1], row_of[::-1], length)
        else:
            cost = _window_costs(d[lo:hi], row_of, length)
        best = np.argmin(cost, axis=1)
        bc = cost[np.arange(best.size), best]
        ok = np.isfinite(bc)
        ws.append(np.arange(lo, hi - length + 1))
        ms.append(np.where(ok, (m - 1 - best) if reverse else best, -1))
        st.append(np.full(best.size, -1 if reverse else 1))
        cs.append(bc)

    def cat(x: list[np.ndarray], dtype: type) -> np.ndarray:
        return np.concatenate(x).astype(dtype) if x else np.zeros(0, dtype=dtype)

    return SequenceMatches(
        int(length), cat(ws, np.int64), cat(ms, np.int64), cat(st, np.int64), cat(cs, np.float64)
    )


def _pair_correct(query: Query, obs: np.ndarray, states: np.ndarray) -> np.ndarray:
    """Elementwise: is ``states`` a correct state of observation ``obs`` (same shape)."""
    counts = np.diff(query.correct_offsets)
    big = np.int64(max(int(query.correct_values.max(initial=0)), int(states.max(initial=0))) + 2)
    keys = (
        np.repeat(np.arange(query.n_observations, dtype=np.int64), counts) * big
        + query.correct_values
    )
    return np.isin(obs * big + states, keys) & (states >= 0)


def _window_ratio(query: Query, obs: np.ndarray, states: np.ndarray) -> float:
    """Fraction of windows (rows of obs/states (W, N)) whose every observation is correct,
    over windows whose observations are all scorable."""
    if obs.size == 0:
        return float("nan")
    scorable = query.scorable[obs].all(axis=1)
    if not scorable.any():
        return float("nan")
    ok = np.asarray(_pair_correct(query, obs, states).all(axis=1))
    return float(ok[scorable].mean())


def _differences(
    descriptor: Descriptor, query: Query, states: MapStates, scale: DifferenceScale
) -> tuple[np.ndarray, np.ndarray | None]:
    d = difference_matrix(
        descriptor, query.heights, query.volumes, states.heights, states.volumes, scale
    )
    d_m = None
    if np.any(query.gear < 0):
        d_m = difference_matrix(
            descriptor,
            query.heights,
            query.volumes,
            states.heights.mirrored(),
            states.volumes.mirrored(),
            scale,
        )
    return d, d_m


def exhaustive_sequence_matching(
    map_rows: Sequence[RowObservation],
    query_rows: Sequence[RowObservation] | Query,
    lengths: Sequence[int] = TABLE2_LENGTHS,
    descriptor: Descriptor = Descriptor.HEIGHT_SIGNATURE,
    scale: DifferenceScale = DifferenceScale.RAW,
) -> dict[int, float]:
    """Correct match ratio of exhaustive sequence matching per sequence length (Table 2).

    Parameters
    ----------
    map_rows : sequence of RowObservation
        The map (states: its trees row by row).
    query_rows : sequence of RowObservation, or Query
        Query rows with truth ids (mapped to states by truth id and row side), or a ready
        :class:`Query`.
    lengths : sequence of int
        Sequence lengths N.
    descriptor : Descriptor
    scale : DifferenceScale
        RAW (paper) or PER_SLICE.

    Returns
    -------
    dict length -> ratio in [0, 1] (NaN if no scorable window of that length)
        Fraction of query windows whose best match puts all N trees on correct states.
    """
    states = map_states(map_rows)
    query = _as_query(map_rows, query_rows)
    d, d_m = _differences(descriptor, query, states, scale)
    out = {}
    for n in lengths:
        sm = _match_windows(d, d_m, query, states, int(n))
        obs = sm.window_start[:, None] + np.arange(sm.length)[None, :]
        out[int(n)] = _window_ratio(query, obs, sm.states())
    return out


def table2(
    map_rows: Sequence[RowObservation],
    query_rows: Sequence[RowObservation] | Query,
    lengths: Sequence[int] = TABLE2_LENGTHS,
    descriptors: Sequence[Descriptor] = tuple(PAPER_TABLE2),
    scale: DifferenceScale = DifferenceScale.RAW,
) -> dict[Descriptor, dict[int, float]]:
    """Table 2: :func:`exhaustive_sequence_matching` for every descriptor."""
    query = _as_query(map_rows, query_rows)
    return {
        Descriptor(desc): exhaustive_sequence_matching(map_rows, query, lengths, desc, scale)
        for desc in descriptors
    }


def format_table2(
    ours: Mapping[Descriptor | str, Mapping[int, float]],
    paper: Mapping[Descriptor, Mapping[int, float]] = PAPER_TABLE2,
) -> str:
    """Plain-text Table 2: our correct match ratio (%) beside the paper's, per length.

    ``ours`` maps a descriptor (or any extra label, e.g. "dtw") to {length: ratio in [0, 1]}.
    """
    cols = list(ours)
    lengths = sorted({n for v in ours.values() for n in v})
    names = [c.value if isinstance(c, Descriptor) else str(c) for c in cols]
    head = "N".rjust(4) + "".join(f" | {n:>24}" for n in names)
    sub = " " * 4 + "".join(f" | {'ours':>11} {'paper':>12}" for _ in names)
    lines = [head, sub, "-" * len(head)]
    for n in lengths:
        cells = []
        for c in cols:
            v = ours[c].get(n, float("nan"))
            p = paper.get(Descriptor(c), {}).get(n) if c in set(Descriptor) else None
            ps = f"{p:12.2f}" if p is not None else " " * 12
            cells.append(f" | {100 * v:11.2f} {ps}")
        lines.append(f"{n:4d}" + "".join(cells))
    return "\n".join(lines)


def sequence_per_observation(
    map_rows: Sequence[RowObservation],
    query: Query,
    length: int = 10,
    descriptor: Descriptor = Descriptor.HEIGHT_SIGNATURE,
    scale: DifferenceScale = DifferenceScale.RAW,
) -> np.ndarray:
    """Exhaustive sequence matching as a per-observation localiser (Fig. 12 baseline).

    Observation t is answered by the best match of the length-N window *ending* at t (the
    causal window, as an online system would use), or, for the first N-1 observations of a
    row, of the row's first window; rows shorter than N use one window of the row's length.

    Returns
    -------
    (T,) int64
        Matched map state of every observation (-1 if none).
    """
    states = map_states(map_rows)
    d, d_m = _differences(descriptor, query, states, scale)
    out = np.full(query.n_observations, -1, dtype=np.int64)
    bounds = np.append(query.row_starts, query.n_observations)
    by_len: dict[int, SequenceMatches] = {}
    for r in range(bounds.size - 1):
        lo, hi = int(bounds[r]), int(bounds[r + 1])
        n = min(int(length), hi - lo)
        if n < 1:
            continue
        if n not in by_len:
            by_len[n] = _match_windows(d, d_m, query, states, n)
        sm = by_len[n]
        pos = {int(w): i for i, w in enumerate(sm.window_start)}
        for t in range(lo, hi):
            w = min(max(t - n + 1, lo), hi - n)
            i = pos[w]
            if sm.map_start[i] >= 0:
                out[t] = sm.map_start[i] + sm.step[i] * (t - w)
    return out


# --- DTW baseline -----------------------------------------------------------------------------


class DtwBackend(StrEnum):
    """Implementation of the subsequence DTW (same recurrence)."""

    NUMBA = "numba"
    DTAIDISTANCE = "dtaidistance"


@numba.njit(cache=True)
def _subsequence_dtw(q, s, penalty2):
    n = q.size
    m = s.size
    prev = np.zeros(m + 1)
    cur = np.empty(m + 1)
    move = np.empty((n, m), dtype=np.int8)  # 0 diagonal, 1 from above (i-1, j), 2 from left
    for i in range(n):
        cur[0] = np.inf
        for j in range(m):
            diag = prev[j]
            up = prev[j + 1] + penalty2
            left = cur[j] + penalty2
            if diag <= up and diag <= left:
                best = diag
                mv = 0
            elif up <= left:
                best = up
                mv = 1
            else:
                best = left
                mv = 2
            x = q[i] - s[j]
            cur[j + 1] = x * x + best
            move[i, j] = mv
        for j in range(m + 1):
            prev[j] = cur[j]
    end = 0
    for j in range(1, m):
        if prev[j + 1] < prev[end + 1]:
            end = j
    cost = prev[end + 1]
    path_j = np.empty(n, dtype=np.int64)  # first series index aligned with each query index
    i = n - 1
    j = end
    while i >= 0:
        path_j[i] = j
        mv = move[i, j]
        if mv == 0:
            i -= 1
            j -= 1
        elif mv == 1:
            i -= 1
        else:
            j -= 1
        if j < 0 and i >= 0:
            for k in range(i + 1):
                path_j[k] = 0
            break
    return cost, end, path_j


def subsequence_dtw(
    query: np.ndarray,
    series: np.ndarray,
    penalty: float = 0.1,
    backend: DtwBackend = DtwBackend.NUMBA,
) -> tuple[float, int, np.ndarray]:
    """Best subsequence DTW alignment of ``query`` (n,) inside ``series`` (m,).

    Returns
    -------
    distance : float
        ``sqrt(accumulated cost) / n`` (dtaidistance's matching function at the best end).
    end : int
        Series index of the best match's last element.
    aligned : (n,) int64
        For each query index, a series index it is aligned with (the first along the path
        for the numba backend, the last for dtaidistance's path).
    """
    q = np.ascontiguousarray(query, dtype=np.float64)
    s = np.ascontiguousarray(series, dtype=np.float64)
    if DtwBackend(backend) is DtwBackend.NUMBA:
        cost, end, aligned = _subsequence_dtw(q, s, float(penalty) ** 2)
        return float(np.sqrt(cost) / q.size), int(end), aligned
    try:
        from dtaidistance.subsequence.dtw import subsequence_alignment
    except ImportError:
        from treeloc.errors import MissingExtraError

        raise MissingExtraError("the dtaidistance DTW backend", "experiments") from None

    # dtaidistance's C code needs writeable buffers
    sa = subsequence_alignment(q.copy(), s.copy(), penalty=penalty, use_c=True)
    match = sa.best_match(minlength=1)
    aligned = np.zeros(q.size, dtype=np.int64)
    for i, j in match.path:
        aligned[int(i)] = int(j)
    return float(sa.matching_function()[match.idx]), int(match.segment[1]), aligned


class DtwProfile(StrEnum):
    """What slice profile of a query window is aligned by the DTW baseline."""

    #: the window's trees' signatures concatenated (only what segmentation delivers)
    CONCATENATED_SIGNATURES = "concatenated_signatures"
    #: the raw pass from the window's first slice to its last, gaps included
    RAW_PASS = "raw_pass"


@dataclass(frozen=True)
class _DtwSeries:
    values: np.ndarray  # all map rows' slice heights, separated by a sentinel slice
    state: np.ndarray  # state of each slice (-1 gaps and sentinels)


_SENTINEL_M = 1.0e3


def _dtw_series(states: MapStates, mirrored: bool, profile: DtwProfile) -> _DtwSeries:
    """Map rows' profiles (raw passes, or their trees' signatures concatenated) in one series."""
    vals, st = [], []
    for r in range(len(states.rows)):
        h = states.rows[r].heights
        s = states.slice_states(r)
        if DtwProfile(profile) is DtwProfile.CONCATENATED_SIGNATURES:
            h, s = h[s >= 0], s[s >= 0]
        if mirrored:
            h, s = h[::-1], s[::-1]
        vals += [h, np.array([_SENTINEL_M])]
        st += [s, np.array([-1])]
    return _DtwSeries(np.concatenate(vals), np.concatenate(st).astype(np.int64))


def _dtw_window(
    row: RowObservation,
    first: int,
    last: int,
    series: _DtwSeries,
    penalty: float,
    backend: DtwBackend,
    profile_kind: DtwProfile = DtwProfile.CONCATENATED_SIGNATURES,
) -> np.ndarray:
    """Map state of trees ``first..last`` (inclusive, row-local) of one query row."""
    starts = row.starts[first : last + 1]
    stops = row.stops[first : last + 1]
    if DtwProfile(profile_kind) is DtwProfile.RAW_PASS:
        a0 = int(starts[0])
        profile = row.heights[a0 : int(stops[-1])]
        lo, hi = starts - a0, stops - a0
    else:
        profile = np.concatenate([row.heights[a:b] for a, b in zip(starts, stops, strict=True)])
        hi = np.cumsum(stops - starts)
        lo = hi - (stops - starts)
    _, _, aligned = subsequence_dtw(profile, series.values, penalty, backend)
    out = np.full(last - first + 1, -1, dtype=np.int64)
    for k in range(out.size):
        hit = series.state[aligned[int(lo[k]) : int(hi[k])]]
        hit = hit[hit >= 0]
        if hit.size:
            vals, counts = np.unique(hit, return_counts=True)
            out[k] = vals[np.argmax(counts)]
    return out


def dtw_sequence_matching(
    map_rows: Sequence[RowObservation],
    query_rows: Sequence[RowObservation] | Query,
    lengths: Sequence[int] = TABLE2_LENGTHS,
    penalty: float = 0.1,
    backend: DtwBackend = DtwBackend.NUMBA,
    max_windows: int | None = None,
    seed: int = 0,
    profile: DtwProfile = DtwProfile.CONCATENATED_SIGNATURES,
) -> dict[int, float]:
    """DTW baseline at the Table 2 lengths: correct ratio of windows of N query trees.

    Each window's slice-height profile is aligned by subsequence DTW with the map's rows
    (mirrored rows for a reverse-gear query row); the window is correct when all N trees get
    a correct state. ``max_windows`` evaluates a seeded random subset of windows per length.
    ``profile``: the window's signatures concatenated (default) or the raw pass (gaps
    included; blind to the query's segmentation, so immune to its errors).
    """
    states = map_states(map_rows)
    query = _as_query(map_rows, query_rows)
    series = {False: _dtw_series(states, False, profile)}
    if np.any(query.gear < 0):
        series[True] = _dtw_series(states, True, profile)
    rng = np.random.default_rng(seed)
    out = {}
    for n in lengths:
        windows = [(r, k) for r, row in enumerate(query.rows) for k in range(row.n_trees - n + 1)]
        if max_windows is not None and len(windows) > max_windows:
            pick = np.sort(rng.choice(len(windows), max_windows, replace=False))
            windows = [windows[i] for i in pick]
        obs = np.zeros((len(windows), n), dtype=np.int64)
        st = np.zeros((len(windows), n), dtype=np.int64)
        for w, (r, k) in enumerate(windows):
            row = query.rows[r]
            obs[w] = query.row_starts[r] + k + np.arange(n)
            st[w] = _dtw_window(row, k, k + n - 1, series[row.gear < 0], penalty, backend, profile)
        out[int(n)] = _window_ratio(query, obs, st)
    return out


def dtw_per_observation(
    map_rows: Sequence[RowObservation],
    query: Query,
    length: int = 10,
    penalty: float = 0.1,
    backend: DtwBackend = DtwBackend.NUMBA,
    profile: DtwProfile = DtwProfile.CONCATENATED_SIGNATURES,
) -> np.ndarray:
    """DTW as a per-observation localiser (Fig. 12 baseline): each query row is cut into
    consecutive chunks of ``length`` trees (the last chunk ends at the row's end and may
    overlap the previous one), each chunk aligned once. Returns (T,) int64 states (-1 none)."""
    states = map_states(map_rows)
    series = {False: _dtw_series(states, False, profile)}
    if np.any(query.gear < 0):
        series[True] = _dtw_series(states, True, profile)
    out = np.full(query.n_observations, -1, dtype=np.int64)
    for r, row in enumerate(query.rows):
        k = row.n_trees
        n = min(int(length), k)
        if n < 1:
            continue
        base = int(query.row_starts[r])
        for first in range(0, k, n):
            first = min(first, k - n)
            res = _dtw_window(
                row, first, first + n - 1, series[row.gear < 0], penalty, backend, profile
            )
            out[base + first : base + first + n] = res
    return out
