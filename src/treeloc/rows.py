"""Row passes from the vehicle heading; along-row and lateral coordinates (paper 3.1).

A *row pass* is a stretch of near-constant heading between headland turns: one side of one line
of trees, scanned once. Points of turns belong to no pass. Each pass gets

- ``s``: metres along the pass's smoothed vehicle path, increasing in the direction of travel
  (so a pass driven in reverse gear is seen in mirrored order, as the vehicle sees it);
- ``lateral``: metres from the smoothed path, positive towards the sensor side.

Points are projected onto the smoothed path by their own position, not by the sensor pose at
their time stamp: yaw wobble tilts the scan plane, and projecting by position keeps a trunk at
one ``s`` however the plane was tilted when it was hit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.ndimage import uniform_filter1d

from treeloc.config import RowConfig
from treeloc.survey import Trajectory


@dataclass(frozen=True)
class RowPass:
    """One row pass.

    Attributes
    ----------
    row_id : pass number in time order, from 0.
    t_start, t_end : time span, seconds.
    path_s : (P,) float64, arc length of the resampled smoothed path, metres from 0.
    path_xy : (P, 2) float64, the smoothed path (survey frame relative to the survey origin).
    heading : mean yaw of the vehicle over the pass, radians.
    gear : +1 if it moved forward (along its yaw), -1 in reverse gear.
    """

    row_id: int
    t_start: float
    t_end: float
    path_s: NDArray[np.float64]
    path_xy: NDArray[np.float64]
    heading: float
    gear: int

    @property
    def length_m(self) -> float:
        return float(self.path_s[-1])

    def sensor_normal(self, sensor_side: int) -> NDArray[np.float64]:
        """(2,) unit vector from the vehicle towards the sensor side (right of the yaw for +1)."""
        right = np.array([np.sin(self.heading), -np.cos(self.heading)])
        return right * sensor_side

    def to_xy(
        self, s: NDArray[np.float64], lateral: NDArray[np.float64], sensor_side: int
    ) -> NDArray[np.float64]:
        """Map along-row / lateral coordinates back to the survey frame, (K, 2)."""
        s = np.asarray(s, dtype=np.float64)
        lateral = np.asarray(lateral, dtype=np.float64)
        c = np.column_stack(
            [
                np.interp(s, self.path_s, self.path_xy[:, 0]),
                np.interp(s, self.path_s, self.path_xy[:, 1]),
            ]
        )
        return c + lateral[:, None] * self.sensor_normal(sensor_side)[None, :]


def _smooth(values: NDArray[np.float64], window: int) -> NDArray[np.float64]:
    if window <= 1:
        return values
    return uniform_filter1d(values, size=window, mode="nearest")


def find_row_passes(traj: Trajectory, cfg: RowConfig) -> list[RowPass]:
    """Split a trajectory into row passes by its heading (paper 3.1).

    Parameters
    ----------
    traj : the vehicle trajectory.
    cfg : thresholds.

    Returns
    -------
    The passes in time order; stretches shorter than ``cfg.min_row_length_m`` are dropped.
    """
    t = traj.time
    xy = traj.xyz[:, :2]
    dt = float(np.median(np.diff(t)))
    win = max(1, int(round(cfg.heading_smoothing_s / dt)))
    yaw = np.unwrap(traj.yaw)
    yaw_rate = np.gradient(_smooth(yaw, win), t)
    vel = np.gradient(xy, t, axis=0)
    vel = np.column_stack([_smooth(vel[:, 0], win), _smooth(vel[:, 1], win)])
    speed = np.hypot(vel[:, 0], vel[:, 1])
    straight = (np.abs(yaw_rate) < cfg.max_yaw_rate_rad_s) & (speed > cfg.min_speed_m_s)

    # Straight runs broken only by a wobble (the heading on both sides agrees) are one pass.
    runs: list[tuple[int, int]] = []
    for a, b in _runs(straight):
        if (
            runs
            and abs(float(np.median(yaw[a:b]) - np.median(yaw[runs[-1][0] : runs[-1][1]])))
            < cfg.max_heading_deviation_rad
        ):
            runs[-1] = (runs[-1][0], b)
        else:
            runs.append((a, b))
    passes: list[RowPass] = []
    for a, b in runs:
        for a2, b2 in _split_by_heading(yaw[a:b], cfg.max_heading_deviation_rad):
            i0, i1 = a + a2, a + b2
            seg_xy = xy[i0:i1]
            if i1 - i0 < 3:
                continue
            step = np.hypot(*np.diff(seg_xy, axis=0).T)
            if step.sum() < cfg.min_row_length_m:
                continue
            heading = float(np.median(yaw[i0:i1]))
            h = np.array([np.cos(heading), np.sin(heading)])
            gear = 1 if float(np.sum(vel[i0:i1] @ h)) >= 0 else -1
            path_s, path_xy = _smoothed_path(seg_xy, cfg)
            passes.append(
                RowPass(
                    row_id=len(passes),
                    t_start=float(t[i0]),
                    t_end=float(t[i1 - 1]),
                    path_s=path_s,
                    path_xy=path_xy,
                    heading=float(np.arctan2(np.sin(heading), np.cos(heading))),
                    gear=gear,
                )
            )
    return passes


def _runs(mask: NDArray[np.bool_]) -> list[tuple[int, int]]:
    """Half-open index ranges where ``mask`` is True."""
    padded = np.concatenate([[False], mask, [False]])
    edges = np.flatnonzero(np.diff(padded.astype(np.int8)))
    return list(zip(edges[0::2].tolist(), edges[1::2].tolist(), strict=True))


def _split_by_heading(yaw: NDArray[np.float64], tol: float) -> list[tuple[int, int]]:
    """Split a straight run where its heading drifts more than ``tol`` from where it started."""
    out: list[tuple[int, int]] = []
    start = 0
    ref = float(np.median(yaw[: max(1, min(len(yaw), 100))]))
    for i in range(len(yaw)):
        if abs(yaw[i] - ref) > tol:
            out.append((start, i))
            start = i
            ref = float(np.median(yaw[i : i + 100]))
    out.append((start, len(yaw)))
    return out


def _smoothed_path(
    xy: NDArray[np.float64], cfg: RowConfig
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Resample a path at even arc length and smooth it; returns (s (P,), xy (P, 2))."""
    step = np.hypot(*np.diff(xy, axis=0).T)
    keep = np.concatenate([[True], step > 1e-6])
    xy = xy[keep]
    s_raw = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
    n = max(2, int(np.ceil(s_raw[-1] / cfg.path_step_m)) + 1)
    s_even = np.linspace(0.0, s_raw[-1], n)
    res = np.column_stack([np.interp(s_even, s_raw, xy[:, 0]), np.interp(s_even, s_raw, xy[:, 1])])
    win = max(1, int(round(cfg.path_smoothing_m / cfg.path_step_m)) | 1)
    if win < n:
        # Smooth the deviation from the chord so the ends are not pulled inwards.
        chord = res[0] + (s_even / s_even[-1])[:, None] * (res[-1] - res[0])
        res = chord + np.column_stack(
            [_smooth(res[:, 0] - chord[:, 0], win), _smooth(res[:, 1] - chord[:, 1], win)]
        )
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(res, axis=0).T))])
    return s, res


def pass_points(gps_time: NDArray[np.float64], rows: list[RowPass]) -> NDArray[np.int64]:
    """Row pass of every point by its time stamp; -1 for points of turns. Shape (N,)."""
    starts = np.array([r.t_start for r in rows])
    ends = np.array([r.t_end for r in rows])
    k = np.searchsorted(starts, gps_time, side="right") - 1
    out = np.full(gps_time.shape[0], -1, dtype=np.int64)
    ok = k >= 0
    ok[ok] &= gps_time[ok] <= ends[k[ok]]
    out[ok] = k[ok]
    return out


def row_coordinates(
    xy: NDArray[np.float64], row: RowPass, sensor_side: int
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Along-row ``s`` and ``lateral`` of points, by projection onto the smoothed path.

    Parameters
    ----------
    xy : (N, 2) float64 point positions (relative to the survey origin).
    row : the pass.
    sensor_side : +1 right, -1 left.

    Returns
    -------
    s : (N,) metres along the path (may lie slightly outside [0, length] at the ends).
    lateral : (N,) metres, positive towards the sensor side.
    """
    path_s, path_xy = row.path_s, row.path_xy
    tang = np.gradient(path_xy, path_s, axis=0)
    tang /= np.linalg.norm(tang, axis=1, keepdims=True)
    # Start from the nearest path vertex (a KD-tree over the path), then refine along the tangent.
    from scipy.spatial import cKDTree

    _, k = cKDTree(path_xy).query(xy, workers=-1)
    s = path_s[k]
    for _ in range(2):
        cx = np.interp(s, path_s, path_xy[:, 0])
        cy = np.interp(s, path_s, path_xy[:, 1])
        tx = np.interp(s, path_s, tang[:, 0])
        ty = np.interp(s, path_s, tang[:, 1])
        s = s + (xy[:, 0] - cx) * tx + (xy[:, 1] - cy) * ty
    cx = np.interp(s, path_s, path_xy[:, 0])
    cy = np.interp(s, path_s, path_xy[:, 1])
    tx = np.interp(s, path_s, tang[:, 0])
    ty = np.interp(s, path_s, tang[:, 1])
    # Extrapolate linearly beyond the path ends (np.interp clamps).
    over = s - np.clip(s, path_s[0], path_s[-1])
    cx = cx + over * tx
    cy = cy + over * ty
    n = row.sensor_normal(sensor_side)
    # Sign of the normal relative to the path tangent: lateral uses the vehicle's sensor side.
    lateral = (xy[:, 0] - cx) * n[0] + (xy[:, 1] - cy) * n[1]
    return s, lateral


def estimate_line_offset(
    lateral: NDArray[np.float64], height: NDArray[np.float64], cfg: RowConfig | None = None
) -> float:
    """Lateral offset of the scanned line of trees: the trunk line, from the data.

    Trunks are solid and sit on the line, so hits 0.5-1.3 m above ground (above the weeds,
    mostly below the crowns) cluster there. Of the peaks of their lateral histogram on the
    sensor side, the nearest one holding at least 40% of the strongest is taken (the next line's
    trunks, seen through gaps, are farther and weaker). Where a pass holds few such hits, canopy
    hits (1.5-4 m) stand in.
    """
    cfg = cfg or RowConfig()
    near, far = 0.5, cfg.line_search_max_m
    sel = (lateral > near) & (lateral < far)
    for lo, hi in (cfg.trunk_band_m, cfg.canopy_band_m):
        m = sel & (height > lo) & (height < hi)
        if np.count_nonzero(m) >= cfg.line_min_hits:
            hist, edges = np.histogram(lateral[m], bins=np.arange(near, far + 1e-9, 0.1))
            hist = uniform_filter1d(hist.astype(np.float64), 5)
            is_peak = (hist >= np.roll(hist, 1)) & (hist >= np.roll(hist, -1))
            is_peak &= hist >= cfg.line_peak_fraction * hist.max()
            peak = int(np.flatnonzero(is_peak)[0])
            return float(0.5 * (edges[peak] + edges[peak + 1]))
    return float(np.median(lateral[sel])) if np.any(sel) else cfg.default_line_offset_m
