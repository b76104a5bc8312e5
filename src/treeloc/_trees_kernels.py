"""Numba kernels of the tree stage (:mod:`treeloc.pipeline`, ``TrunkMethod.COLUMN``).

Imported lazily, so that importing the pipeline (and loading a config) does not import numba.
:func:`trunk_candidates` finds the trunk windows of every segment of a pass in one call: the
numbers of the grid, bin counts and box sums it replaced (the same operations in the same
order: counts and weighted sums accumulated in point order, box sums as differences of
running sums along the row, then across it), without a grid of numpy temporaries per segment.
"""

from __future__ import annotations

import numba as nb
import numpy as np


@nb.njit(cache=True, nogil=True, inline="always")
def _box_sum_2d(a, w0, w1):  # type: ignore[no-untyped-def]
    """Sum of ``a`` (ni, nj) over the box of ``(2 w0 + 1) x (2 w1 + 1)`` cells centred on
    each cell (cells beyond the edges count as 0): running sums along axis 0, their
    differences, then the same along axis 1."""
    ni, nj = a.shape
    c = np.empty((ni, nj))
    for j in range(nj):
        acc = 0.0
        for i in range(ni):
            acc += a[i, j]
            c[i, j] = acc
    r = np.empty((ni, nj))
    for i in range(ni):
        top = min(i + w0, ni - 1)
        below = i - w0 - 1
        for j in range(nj):
            r[i, j] = c[top, j] - c[below, j] if below >= 0 else c[top, j]
    for i in range(ni):
        acc = 0.0
        for j in range(nj):
            acc += r[i, j]
            c[i, j] = acc
    out = np.empty((ni, nj))
    for i in range(ni):
        for j in range(nj):
            top = min(j + w1, nj - 1)
            below = j - w1 - 1
            out[i, j] = c[i, top] - c[i, below] if below >= 0 else c[i, top]
    return out


@nb.njit(cache=True, nogil=True)
def trunk_candidates(  # type: ignore[no-untyped-def]
    s,
    lateral,
    height,
    seg_points,
    seg_offsets,
    line_m,
    lateral_max_m,
    band_lo,
    band_hi,
    grid_m,
    cover_bin_m,
    min_cover,
    min_hits,
    max_foot_m,
    half_along,
    half_lateral,
):
    """The trunk windows of each segment (``seg_points[seg_offsets[k]:seg_offsets[k + 1]]``
    indexes segment ``k``'s points), most hits first (stable), concatenated.

    A segment's hits are its points within ``lateral_max_m`` of ``line_m`` and strictly inside
    the height band ``(band_lo, band_hi)``; cells of ``grid_m`` from their smallest ``s`` and
    lateral; ``n_bins`` height bins of ``cover_bin_m`` (the last one takes the rest). A window
    (box of ``2 half + 1`` cells) is a candidate if its hits fill ``min_cover`` of the bins,
    one lies below ``max_foot_m`` and there are ``min_hits`` of them.

    Returns ``(s_m, lateral_m, n_hits, lo_m, hi_m, offsets)``: per candidate its hits' mean
    along-row and lateral, their number and its window's along-row bounds; ``offsets`` (K + 1,)
    delimits each segment's candidates.
    """
    n_seg = seg_offsets.shape[0] - 1
    n_bins = max(int(np.ceil((band_hi - band_lo) / cover_bin_m)), 1)
    cap = 1024
    out_s = np.empty(cap)
    out_l = np.empty(cap)
    out_n = np.empty(cap, dtype=np.int64)
    out_lo = np.empty(cap)
    out_hi = np.empty(cap)
    offsets = np.zeros(n_seg + 1, dtype=np.int64)
    m = 0
    for k in range(n_seg):
        a, b = seg_offsets[k], seg_offsets[k + 1]
        hs = np.empty(b - a)
        hl = np.empty(b - a)
        hh = np.empty(b - a)
        n = 0
        for q in range(a, b):
            p = seg_points[q]
            if abs(lateral[p] - line_m) < lateral_max_m and band_lo < height[p] < band_hi:
                hs[n] = s[p]
                hl[n] = lateral[p]
                hh[n] = height[p]
                n += 1
        if n < min_hits:
            offsets[k + 1] = m
            continue
        s0 = hs[0]
        l0 = hl[0]
        for q in range(n):
            s0 = min(s0, hs[q])
            l0 = min(l0, hl[q])
        ci = np.empty(n, dtype=np.int64)
        cj = np.empty(n, dtype=np.int64)
        ni = 0
        nj = 0
        for q in range(n):
            ci[q] = int(np.floor((hs[q] - s0) / grid_m))
            cj[q] = int(np.floor((hl[q] - l0) / grid_m))
            ni = max(ni, ci[q] + 1)
            nj = max(nj, cj[q] + 1)
        occ = np.zeros((ni, nj, n_bins))
        foot = np.zeros((ni, nj))
        sum_s = np.zeros((ni, nj))
        sum_l = np.zeros((ni, nj))
        for q in range(n):
            i, j = ci[q], cj[q]
            kb = min(int(np.floor((hh[q] - band_lo) / cover_bin_m)), n_bins - 1)
            occ[i, j, kb] += 1.0
            if hh[q] < max_foot_m:
                foot[i, j] += 1.0
            sum_s[i, j] += hs[q] - s0
            sum_l[i, j] += hl[q] - l0
        hits = np.zeros((ni, nj))
        filled = np.zeros((ni, nj))
        for kb in range(n_bins):
            box = _box_sum_2d(occ[:, :, kb].copy(), half_along, half_lateral)
            for i in range(ni):
                for j in range(nj):
                    hits[i, j] += box[i, j]
                    if box[i, j] > 0.5:
                        filled[i, j] += 1.0
        foot_box = _box_sum_2d(foot, half_along, half_lateral)
        w_s = _box_sum_2d(sum_s, half_along, half_lateral)
        w_l = _box_sum_2d(sum_l, half_along, half_lateral)
        first = m
        for i in range(ni):
            for j in range(nj):
                if (
                    filled[i, j] / n_bins >= min_cover - 1e-9
                    and hits[i, j] >= min_hits - 0.5
                    and foot_box[i, j] > 0.5
                ):
                    if m == out_s.shape[0]:
                        out_s = np.concatenate((out_s, np.empty(m)))
                        out_l = np.concatenate((out_l, np.empty(m)))
                        out_n = np.concatenate((out_n, np.empty(m, dtype=np.int64)))
                        out_lo = np.concatenate((out_lo, np.empty(m)))
                        out_hi = np.concatenate((out_hi, np.empty(m)))
                    nk = hits[i, j]
                    out_s[m] = s0 + w_s[i, j] / nk
                    out_l[m] = l0 + w_l[i, j] / nk
                    out_n[m] = int(np.rint(nk))
                    out_lo[m] = s0 + (i - half_along) * grid_m
                    out_hi[m] = out_lo[m] + (2 * half_along + 1) * grid_m
                    m += 1
        if m - first > 1:  # most hits first, ties in grid order
            by = np.argsort(-out_n[first:m], kind="mergesort") + first
            out_s[first:m] = out_s[by]
            out_l[first:m] = out_l[by]
            out_n[first:m] = out_n[by]
            out_lo[first:m] = out_lo[by]
            out_hi[first:m] = out_hi[by]
        offsets[k + 1] = m
    return out_s[:m], out_l[:m], out_n[:m], out_lo[:m], out_hi[:m], offsets


@nb.njit(cache=True, nogil=True)
def window_extent(  # type: ignore[no-untyped-def]
    s, lateral, height, points, lo_m, hi_m, lateral_m, lateral_tol_m, band_lo, band_hi
):
    """Along-row extent (max - min of ``s``, m) of ``points`` in the window ``[lo_m, hi_m)``,
    within ``lateral_tol_m`` of ``lateral_m`` and strictly inside the height band; -1 if none."""
    lo = np.inf
    hi = -np.inf
    for q in range(points.shape[0]):
        p = points[q]
        x = s[p]
        if (
            lo_m <= x < hi_m
            and abs(lateral[p] - lateral_m) <= lateral_tol_m
            and band_lo < height[p] < band_hi
        ):
            lo = min(lo, x)
            hi = max(hi, x)
    return hi - lo if hi >= lo else -1.0
