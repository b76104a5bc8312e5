"""Slice features of one row side: height, voxel volume, difference of moving averages.

Paper section 3.1: the row is quantised along the direction of travel into
vertical slices 0.2 m wide. Per slice: the height is the maximum height above ground of its
points; the volume is the number of occupied cubic voxels in the slice times the voxel volume;
and, for the boundary state of the segmentation, the difference between a broad and a narrow
moving average of the volume (a dip in local volume relative to its surroundings marks where
two canopies meet; paper Fig. 4).
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
from scipy.ndimage import uniform_filter1d

from treeloc.config import SliceConfig

__all__ = [
    "SliceConfig",
    "SliceFeatures",
    "compute_slices",
    "difference_of_moving_averages",
    "moving_average",
    "slice_of",
]


@dataclass(frozen=True)
class SliceFeatures:
    """Per-slice features of one row side.

    Slice ``i`` covers along-row positions ``[s0_m + i * slice_width_m,
    s0_m + (i + 1) * slice_width_m)``.

    Attributes
    ----------
    s0_m : float
        Along-row start of slice 0 (m).
    slice_width_m : float
        Slice width (m).
    height : (T,) float64
        Maximum height above ground of the slice's points (m), 0 where empty (and never
        negative).
    volume : (T,) float64
        Occupied voxels times the voxel volume (m^3).
    dma : (T,) float64
        Broad minus narrow moving average of ``volume`` (m^3): positive where the local volume
        is lower than its surroundings (a dip, where two canopies meet), negative on a bulge.
        Slices without points are left out of the averages
        (:func:`difference_of_moving_averages`).
    n_points : (T,) int64
        Number of points in the slice.
    """

    s0_m: float
    slice_width_m: float
    height: np.ndarray
    volume: np.ndarray
    dma: np.ndarray
    n_points: np.ndarray

    @property
    def n_slices(self) -> int:
        """Number of slices ``T``."""
        return int(self.height.shape[0])

    def centres_m(self) -> np.ndarray:
        """Along-row centre of each slice, (T,) metres."""
        return self.s0_m + (np.arange(self.n_slices) + 0.5) * self.slice_width_m


@numba.njit(cache=True, nogil=True, inline="always")
def _slice_index(s, s_lo, w, n_slices, clamp):  # type: ignore[no-untyped-def]
    """``(rel, idx, kept)`` of one point: its position in slices, its slice (the last one
    closing at the end where ``clamp``), and whether it falls in ``[0, n_slices)``."""
    rel = (s - s_lo) / w
    idx = np.int64(np.floor(rel))
    if clamp:
        idx = min(idx, n_slices - 1)
    return rel, idx, 0 <= idx < n_slices


@numba.njit(cache=True, nogil=True)
def _slice_heights(s, lateral, height, s_lo, w, n_slices, clamp, vmin, edge):  # type: ignore[no-untyped-def]
    """Per slice the largest height (0 where none is larger) and the points, over the points
    in the slicing; and over those above ``vmin`` (the volume's points) their number and the
    extent of their voxel indices: ``(h, n, n_vox, lat_lo, lat_hi, z_hi)``. The numbers of
    :func:`compute_slices`'s array code, in one pass."""
    h = np.zeros(n_slices)
    n = np.zeros(n_slices, dtype=np.int64)
    n_vox = 0
    lat_lo = np.int64(0)
    lat_hi = np.int64(0)
    z_hi = np.int64(0)
    for i in range(s.shape[0]):
        _rel, k, kept = _slice_index(s[i], s_lo, w, n_slices, clamp)
        if not kept:
            continue
        n[k] += 1
        if height[i] > h[k]:
            h[k] = height[i]
        if height[i] > vmin:
            lat = np.int64(np.floor(lateral[i] / edge))
            z = np.int64(np.floor(height[i] / edge))
            if n_vox == 0:
                lat_lo = lat
                lat_hi = lat
                z_hi = z
            else:
                lat_lo = min(lat_lo, lat)
                lat_hi = max(lat_hi, lat)
                z_hi = max(z_hi, z)
            n_vox += 1
    return h, n, n_vox, lat_lo, lat_hi, z_hi


@numba.njit(cache=True, nogil=True)
def _occupied_voxels(  # type: ignore[no-untyped-def]
    s, lateral, height, s_lo, w, n_slices, clamp, vmin, edge, n_along, lat_lo, n_lat, n_z
):
    """Occupied voxels per slice, on a bitmap over the bounding voxel grid: the keys of
    :func:`compute_slices` (slice, along-row voxel in it, lateral, height), computed point by
    point as its array code computes them."""
    per_slice = n_along * n_lat * n_z
    occ = np.zeros(n_slices * per_slice, dtype=np.bool_)
    counts = np.zeros(n_slices, dtype=np.int64)
    for i in range(s.shape[0]):
        rel, k, kept = _slice_index(s[i], s_lo, w, n_slices, clamp)
        if not kept or not height[i] > vmin:
            continue
        a = np.int64((rel - k) * w / edge)
        a = min(max(a, 0), n_along - 1)
        lat = np.int64(np.floor(lateral[i] / edge)) - lat_lo
        z = np.int64(np.floor(height[i] / edge))
        key = ((k * n_along + a) * n_lat + lat) * n_z + z
        if not occ[key]:
            occ[key] = True
            counts[k] += 1  # key // per_slice: every other part of the key is in its range
    return counts


# Above this many voxels in the slicing's bounding grid, count with a sort instead of a bitmap.
_DENSE_VOXEL_LIMIT = 200_000_000


def _window_slices(width_m: float, slice_width_m: float) -> int:
    """An odd window length in slices close to ``width_m`` (at least 1)."""
    half = int(round(width_m / slice_width_m / 2.0 - 0.5))
    return 2 * max(half, 0) + 1


def moving_average(x: np.ndarray, width_m: float, slice_width_m: float) -> np.ndarray:
    """Centred moving average over an odd window of about ``width_m``, edges held constant.

    Parameters
    ----------
    x : (T,) float64
    width_m, slice_width_m : float
        Window width and slice width (m).

    Returns
    -------
    (T,) float64
    """
    x = np.asarray(x, dtype=np.float64)
    if x.size == 0:
        return x.copy()
    return uniform_filter1d(x, size=_window_slices(width_m, slice_width_m), mode="nearest")


def difference_of_moving_averages(
    volume: np.ndarray, observed: np.ndarray, cfg: SliceConfig
) -> np.ndarray:
    """Broad minus narrow moving average of volume over the observed slices (paper Fig. 4).

    Slices that no scan line reached (no points at all: the scanner moved more than a slice
    between two scans) are left out of both averages rather than counted as empty, so a
    sparse scan does not invent dips. With every slice observed this is the plain difference
    of centred moving averages.

    Parameters
    ----------
    volume : (T,) float64
        Slice volumes (m^3).
    observed : (T,) bool
        Slices with at least one point.
    cfg : SliceConfig
        Window widths.

    Returns
    -------
    (T,) float64
        ``MA_broad - MA_narrow`` (m^3); 0 where a window holds no observed slice.
    """
    volume = np.asarray(volume, dtype=np.float64)
    weight = np.asarray(observed, dtype=np.float64)
    out = []
    for width in (cfg.dma_broad_m, cfg.dma_narrow_m):
        num = moving_average(volume * weight, width, cfg.slice_width_m)
        den = moving_average(weight, width, cfg.slice_width_m)
        with np.errstate(invalid="ignore", divide="ignore"):
            out.append(np.where(den > 1e-12, num / np.where(den > 1e-12, den, 1.0), np.nan))
    dma = out[0] - out[1]
    return np.where(np.isfinite(dma), dma, 0.0)


def compute_slices(
    s: np.ndarray,
    lateral: np.ndarray,
    height: np.ndarray,
    cfg: SliceConfig | None = None,
    s_range: tuple[float, float] | None = None,
) -> SliceFeatures:
    """Slice features of one row side (paper 3.1).

    Parameters
    ----------
    s : (N,) float64
        Along-row coordinate of each point (m).
    lateral : (N,) float64
        Lateral coordinate (m); points already restricted to the scanned line of trees.
    height : (N,) float64
        Height above ground (m).
    cfg : SliceConfig, optional
        Defaults to ``SliceConfig()``.
    s_range : (float, float), optional
        ``(s_start, s_end)`` of the slicing; points outside are ignored. Default: from
        ``min(s)`` to ``max(s)``.

    Returns
    -------
    SliceFeatures
        ``T = ceil((s_end - s_start) / slice_width_m)`` slices (at least one when there are
        points), starting at ``s_start``.

    Notes
    -----
    Voxels are aligned with the slice start along the row, with lateral 0 and with height 0;
    a voxel's along-row index is local to its slice, so a slice wider than a voxel holds
    several voxel columns and no voxel straddles two slices. Occupancy is counted on packed
    int64 voxel keys: a bitmap over the bounding voxel grid (numba, one pass), or ``np.unique``
    (one sort) when that grid would exceed 2e8 voxels.
    """
    cfg = cfg or SliceConfig()
    s = np.asarray(s, dtype=np.float64).ravel()
    lateral = np.asarray(lateral, dtype=np.float64).ravel()
    height = np.asarray(height, dtype=np.float64).ravel()
    if not (s.shape == lateral.shape == height.shape):
        raise ValueError(
            f"s, lateral, height differ in length: {s.shape}, {lateral.shape}, {height.shape}"
        )
    if not (np.isfinite(s).all() and np.isfinite(lateral).all() and np.isfinite(height).all()):
        raise ValueError("s, lateral and height must be finite")
    w = cfg.slice_width_m
    if s_range is None:
        if s.size == 0:
            empty = np.zeros(0)
            return SliceFeatures(
                0.0, w, empty, empty.copy(), empty.copy(), np.zeros(0, dtype=np.int64)
            )
        s_lo, s_hi = float(s.min()), float(s.max())
    else:
        s_lo, s_hi = float(s_range[0]), float(s_range[1])
        if not s_hi > s_lo:
            raise ValueError(f"s_range must be increasing, got {s_range}")
    n_slices = max(1, int(np.ceil((s_hi - s_lo) / w - 1e-9)))
    edge = cfg.voxel_edge_m
    n_along = max(1, int(np.ceil(w / edge - 1e-9)))
    vmin = float(cfg.volume_min_height_m)
    clamp = s_range is None  # the point at max(s) closes the last slice
    h_max, n_pts, n_vox, lat_lo, lat_hi, z_hi = _slice_heights(
        s, lateral, height, s_lo, w, n_slices, clamp, vmin, edge
    )
    volume = np.zeros(n_slices)
    if n_vox:
        n_lat, n_z = int(lat_hi - lat_lo) + 1, int(z_hi) + 1
        if n_slices * n_along * n_lat * n_z <= _DENSE_VOXEL_LIMIT:
            counts = _occupied_voxels(
                s,
                lateral,
                height,
                s_lo,
                w,
                n_slices,
                clamp,
                vmin,
                edge,
                n_along,
                lat_lo,
                n_lat,
                n_z,
            )
        else:
            counts = _occupied_voxels_sorted(s, lateral, height, s_lo, w, n_slices, clamp, cfg)
        volume = counts.astype(np.float64) * edge**3
    dma = difference_of_moving_averages(volume, n_pts > 0, cfg)
    return SliceFeatures(
        s0_m=s_lo, slice_width_m=w, height=h_max, volume=volume, dma=dma, n_points=n_pts
    )


def _occupied_voxels_sorted(
    s: np.ndarray,
    lateral: np.ndarray,
    height: np.ndarray,
    s_lo: float,
    w: float,
    n_slices: int,
    clamp: bool,
    cfg: SliceConfig,
) -> np.ndarray:
    """Occupied voxels per slice by one sort of the voxel keys (``np.unique``), for a bounding
    voxel grid too large for a bitmap: the reference array code of :func:`compute_slices`."""
    rel = (s - s_lo) / w
    idx = np.floor(rel).astype(np.int64)
    if clamp:
        np.minimum(idx, n_slices - 1, out=idx)
    else:
        keep = (idx >= 0) & (idx < n_slices)
        if not keep.all():
            idx, rel, lateral, height = idx[keep], rel[keep], lateral[keep], height[keep]
    edge = cfg.voxel_edge_m
    vox = height > cfg.volume_min_height_m
    n_along = max(1, int(np.ceil(w / edge - 1e-9)))
    iv = idx[vox]
    a = np.clip(((rel[vox] - iv) * w / edge).astype(np.int64), 0, n_along - 1)
    lat_i = np.floor(lateral[vox] / edge).astype(np.int64)
    lat_i -= lat_i.min()
    z_i = np.floor(height[vox] / edge).astype(np.int64)
    n_lat = int(lat_i.max()) + 1
    n_z = int(z_i.max()) + 1
    per_slice = n_along * n_lat * n_z
    keys = ((iv * n_along + a) * n_lat + lat_i) * n_z + z_i
    return np.bincount(np.unique(keys) // per_slice, minlength=n_slices)


def slice_of(s: float | np.ndarray, features: SliceFeatures) -> int | np.ndarray:
    """Index of the slice holding along-row position(s) ``s``.

    Parameters
    ----------
    s : float or (N,) float64
        Along-row positions (m).
    features : SliceFeatures

    Returns
    -------
    int or (N,) int64
        Slice index, ``-1`` for positions outside ``[s0_m, s0_m + T * slice_width_m)``.
    """
    arr = np.asarray(s, dtype=np.float64)
    idx = np.floor((arr - features.s0_m) / features.slice_width_m).astype(np.int64)
    idx = np.where((idx >= 0) & (idx < features.n_slices), idx, -1)
    if idx.ndim == 0:
        return int(idx)
    return idx
