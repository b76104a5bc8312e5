"""Numba kernels of the row stage: per-point projection onto a pass's smoothed path.

Imported lazily by :func:`treeloc.rows.row_coordinates`, so that loading a config (which imports
:mod:`treeloc.rows` for its :class:`~treeloc.rows.RowConfig`) does not import numba.
"""

from __future__ import annotations

import numba as nb
import numpy as np
from numpy.typing import NDArray

from treeloc._kernels import sized_kernel

#: points per task of the parallel loop (they share a walk along the time knots)
CHUNK = 4096


#: columns of the path table (one row per vertex): arc length, position, unit tangent, and the
#: slopes of position and tangent over the segment that starts at the vertex (0 on the last)
S, X, Y, TX, TY = 0, 1, 2, 3, 4
SLOPE = 4  # column of the slope of column k is k + SLOPE
N_COLUMNS = 9


def path_table(
    path_s: NDArray[np.float64], path_xy: NDArray[np.float64], tangent: NDArray[np.float64]
) -> NDArray[np.float64]:
    """(P, 9) table of a path for :func:`project_onto_path`.

    Slopes are computed as ``np.interp`` computes them, ``(f[j+1] - f[j]) / (s[j+1] - s[j])``,
    so interpolating with them gives ``np.interp``'s numbers.
    """
    p = path_s.shape[0]
    table = np.zeros((p, N_COLUMNS))
    table[:, S] = path_s
    table[:, X : Y + 1] = path_xy
    table[:, TX : TY + 1] = tangent
    ds = np.diff(path_s)
    with np.errstate(divide="ignore", invalid="ignore"):
        for k in (X, Y, TX, TY):
            table[:-1, k + SLOPE] = np.diff(table[:, k]) / ds
    return table


@nb.njit(cache=True, inline="always")
def _can_stop(
    a: float, b: float, c: float, s: float, inv_c: float, inv_s: float, best: float
) -> bool:
    """Whether no later path vertex can be nearer the point than ``best`` (squared distance).

    A vertex at along-track offset ``a`` and lateral offset ``b`` (``b >= 0``) from the point, on
    a path whose every segment makes an angle with the travel direction of cosine >= ``c`` and
    sine <= ``s``: a vertex ``D`` metres further along has ``a' >= a + D c`` and
    ``|b'| >= b - D s``. The least value of ``max(0, a + D c)^2 + max(0, b - D s)^2`` over
    ``D >= 0`` (a convex function) lies at one of four candidates; stop if none is below
    ``best``.
    """
    for k in range(4):
        if k == 0:
            d = 0.0
        elif k == 1:
            d = s * b - c * a  # stationary point with both terms active (c^2 + s^2 = 1)
        elif k == 2:
            if s <= 0.0:
                continue
            d = b * inv_s
        else:
            d = -a * inv_c
        if d < 0.0:
            d = 0.0
        u = a + d * c
        v = b - d * s
        if (u * u if u > 0.0 else 0.0) + (v * v if v > 0.0 else 0.0) < best:
            return False
    return True


@nb.njit(cache=True, inline="always")
def _segment(x: float, path: NDArray[np.float64], j: int) -> int:
    """Index ``j`` with ``s[j] <= x < s[j+1]`` (clamped to ``[0, P-2]``), walking from a hint."""
    last = path.shape[0] - 2
    if j > last:
        j = last
    if j < 0:
        j = 0
    while j > 0 and x < path[j, S]:
        j -= 1
    while j < last and x >= path[j + 1, S]:
        j += 1
    return j


@nb.njit(cache=True, inline="always")
def _interp(x: float, path: NDArray[np.float64], k: int, j: int) -> float:
    """``np.interp(x, s, column k)`` on segment ``j`` (from :func:`_segment`), clamped."""
    if x <= path[0, S]:
        return path[0, k]
    if x >= path[path.shape[0] - 1, S]:
        return path[path.shape[0] - 1, k]
    return path[j, k + SLOPE] * (x - path[j, S]) + path[j, k]


@nb.njit(cache=True, inline="always")
def _project_one(
    qx: float,
    qy: float,
    g: float,
    path: NDArray[np.float64],
    dir_x: float,
    dir_y: float,
    cos_min: float,
    sin_max: float,
    side: float,
    n_newton: int,
) -> tuple[float, float]:
    """One point of :func:`project_onto_path`, starting from fractional path vertex ``g``."""
    p = path.shape[0]
    inv_c = 1.0 / cos_min
    inv_s = 1.0 / sin_max if sin_max > 0.0 else 0.0
    # 1. The vertex the scan was taken from.
    k0 = min(max(int(np.rint(g)), 0), p - 1)
    # 2. The nearest vertex, searched outwards with a proof of where to stop.
    dx = path[k0, X] - qx
    dy = path[k0, Y] - qy
    best = dx * dx + dy * dy
    kb = k0
    for j in range(k0, p):
        dx = path[j, X] - qx
        dy = path[j, Y] - qy
        d2 = dx * dx + dy * dy
        if d2 < best:
            best = d2
            kb = j
        a = dx * dir_x + dy * dir_y
        b = abs(dy * dir_x - dx * dir_y)
        if _can_stop(a, b, cos_min, sin_max, inv_c, inv_s, best):
            break
    for j in range(k0, -1, -1):
        dx = path[j, X] - qx
        dy = path[j, Y] - qy
        d2 = dx * dx + dy * dy
        if d2 < best:
            best = d2
            kb = j
        a = -(dx * dir_x + dy * dir_y)
        b = abs(dy * dir_x - dx * dir_y)
        if _can_stop(a, b, cos_min, sin_max, inv_c, inv_s, best):
            break
    # 3. Refine along the tangent, then extrapolate linearly beyond the path's ends.
    s = path[kb, S]
    seg = kb
    for _ in range(n_newton):
        seg = _segment(s, path, seg)
        cx = _interp(s, path, X, seg)
        cy = _interp(s, path, Y, seg)
        tx = _interp(s, path, TX, seg)
        ty = _interp(s, path, TY, seg)
        over = s - min(max(s, path[0, S]), path[p - 1, S])
        s = s + (qx - cx - over * tx) * tx + (qy - cy - over * ty) * ty
    seg = _segment(s, path, seg)
    cx = _interp(s, path, X, seg)
    cy = _interp(s, path, Y, seg)
    tx = _interp(s, path, TX, seg)
    ty = _interp(s, path, TY, seg)
    over = s - min(max(s, path[0, S]), path[p - 1, S])
    cx += over * tx
    cy += over * ty
    return s, side * ((qx - cx) * ty - (qy - cy) * tx) / np.sqrt(tx * tx + ty * ty)


@sized_kernel(nogil=True)
def project_onto_path(
    x: NDArray[np.float64],
    y: NDArray[np.float64],
    t: NDArray[np.float64],
    knot_time: NDArray[np.float64],
    knot_index: NDArray[np.float64],
    path: NDArray[np.float64],
    dir_x: float,
    dir_y: float,
    cos_min: float,
    sin_max: float,
    side: float,
    n_newton: int,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Along-path ``s`` and ``lateral`` of points, started from their scan pose.

    Parameters
    ----------
    x, y : (N,) point positions, metres.
    t : (N,) point times, seconds.
    knot_time, knot_index : (M,) the path vertex (fractional index) the vehicle was at, by time.
    path : (P, 9) the path's table (:func:`path_table`).
    dir_x, dir_y : unit travel direction of the pass (its chord).
    cos_min, sin_max : bounds on the angle between any path segment and (dir_x, dir_y).
    side : +1 if the sensor side is to the right of the travel direction (the tangent), -1 if
        to its left: ``lateral`` is measured along the local normal turned that way.
    n_newton : tangent refinement steps after the nearest vertex.

    Returns
    -------
    s, lateral : (N,) metres.

    Notes
    -----
    Each point starts at the vertex its scan was taken from (the time knots), then the nearest
    vertex is found by walking along the path in both directions until :func:`_can_stop`
    proves no farther vertex can be nearer: the same vertex as a KD-tree over all vertices gives
    (up to ties), at a few vertices per point. The refinement is the reference one
    (:func:`treeloc.rows._row_coordinates_kdtree`), step for step.
    """
    n = x.shape[0]
    m = knot_time.shape[0]
    s_out = np.empty(n)
    lat_out = np.empty(n)
    n_chunks = (n + CHUNK - 1) // CHUNK
    for c in nb.prange(n_chunks):
        # Points come in time order: walk the knots along with them, chunk by chunk.
        r = 0
        for i in range(c * CHUNK, min(n, (c + 1) * CHUNK)):
            ti = t[i]
            if ti < knot_time[r] or (r + 1 < m and ti >= knot_time[r + 1] + 1.0):
                r = max(0, np.searchsorted(knot_time, ti, side="right") - 1)
            while r + 1 < m and ti >= knot_time[r + 1]:
                r += 1
            if r + 1 >= m or ti < knot_time[0]:
                g = knot_index[r]
            else:
                g = knot_index[r] + (knot_index[r + 1] - knot_index[r]) * (ti - knot_time[r]) / (
                    knot_time[r + 1] - knot_time[r]
                )
            s_out[i], lat_out[i] = _project_one(
                x[i], y[i], g, path, dir_x, dir_y, cos_min, sin_max, side, n_newton
            )
    return s_out, lat_out


#: largest run of equal primary keys :func:`lexsort_int_float` sorts by insertion
INSERTION_MAX = 32
#: bits of the primary key per pass of :func:`lexsort_int_float`'s radix sort
RADIX_BITS = 9


@nb.njit(cache=True, nogil=True)
def lexsort_int_float(
    primary: NDArray[np.int64], secondary: NDArray[np.float64]
) -> NDArray[np.int64]:
    """``np.lexsort((secondary, primary))``: the stable order by ``primary`` (integers), then
    by ``secondary`` (no NaN). A least-significant-digit radix sort of ``primary`` (stable,
    O(n) per :data:`RADIX_BITS` of its range), then each run of equal ``primary`` stably by
    ``secondary`` (insertion, or a merge sort for long runs), where numpy's lexsort makes two
    indirect merge sorts of the whole."""
    n = primary.shape[0]
    order = np.arange(n)
    if n == 0:
        return order
    lo = primary[0]
    hi = primary[0]
    for i in range(n):
        lo = min(lo, primary[i])
        hi = max(hi, primary[i])
    n_buckets = 1 << RADIX_BITS
    mask = n_buckets - 1
    other = np.empty(n, dtype=np.int64)
    counts = np.empty(n_buckets + 1, dtype=np.int64)
    shift = 0
    while shift == 0 or (hi - lo) >> shift:
        counts[:] = 0
        for i in range(n):
            counts[((primary[order[i]] - lo) >> shift & mask) + 1] += 1
        for k in range(1, n_buckets + 1):
            counts[k] += counts[k - 1]
        for i in range(n):
            item = order[i]
            k = (primary[item] - lo) >> shift & mask
            other[counts[k]] = item
            counts[k] += 1
        order, other = other, order
        shift += RADIX_BITS
    a = 0
    while a < n:
        b = a + 1
        while b < n and primary[order[b]] == primary[order[a]]:
            b += 1
        if b - a <= INSERTION_MAX:
            for i in range(a + 1, b):
                item = order[i]
                key = secondary[item]
                j = i - 1
                while j >= a and secondary[order[j]] > key:
                    order[j + 1] = order[j]
                    j -= 1
                order[j + 1] = item
        else:
            run = order[a:b].copy()
            by_key = np.argsort(secondary[run], kind="mergesort")
            for i in range(b - a):
                order[a + i] = run[by_key[i]]
        a = b
    return order
