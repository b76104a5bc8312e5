"""Row passes from the vehicle heading; along-row and lateral coordinates (paper 3.1).

A *row pass* is a stretch between headland turns, straight or following a gentle bend: one side
of one line of trees, scanned once, in one gear. Points of turns belong to no pass. Passes are
split

- at headland turns: where the yaw rate is high, or where the path bends tighter than
  ``min_bend_radius_m`` over ``bend_window_m`` of travel (a turn driven slowly); a row that bends
  gently (a radius of 150 m) stays one pass however far its heading turns along it;
- where the direction of motion relative to the heading flips (a gear change: the vehicle keeps
  its heading, its motion reverses), with or without a stop in between;
- at the ends of partial rows: where the path leaves its alley sideways (entering or leaving a
  row mid-way), even when the heading before and after agrees, and at gaps in the poses
  longer than a stop, unless the path goes on where it left off.

A *stop* is a stretch of at least ``stop_min_s`` where the vehicle moves slower than
``min_speed_m_s``. The stretches on either side of a stop are one pass if the motion goes on the
same way along the same side, two if it reverses. Points scanned during a stop are dropped: the
scanner sweeps one plane over and over while the row coordinate stands still, which would pile
the returns of one slice and pull a trunk estimate towards it; the scans of the approach and the
departure still cover that slice.

Each pass gets

- ``s``: metres along the pass's smoothed vehicle path, increasing in the direction of travel
  (so a pass driven in reverse gear is seen in mirrored order, as the vehicle sees it);
- ``lateral``: signed metres from the smoothed path along its local normal, positive towards
  the sensor side; :meth:`RowPass.to_xy` inverts the mapping with the local tangent, so along a
  curved row ``s`` is arc length and ``lateral`` the distance across the bend.

Points are projected onto the smoothed path by their own position, not by the sensor pose at
their time stamp: yaw wobble tilts the scan plane, and projecting by position keeps a trunk at
one ``s`` however the plane was tilted when it was hit. The time stamp only tells where to start
looking: the search begins at the path vertex the vehicle was at and stops where no farther
vertex can be nearer (:mod:`treeloc._rows_kernels`).
"""

from __future__ import annotations

import contextlib
import threading
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.ndimage import uniform_filter1d

from treeloc.config import RowConfig
from treeloc.survey import Trajectory

#: tangent refinement steps after the nearest path vertex
NEWTON_STEPS = 2
#: below this cosine between a path segment and the pass's chord the bounded search is not
#: worth it (and its bound needs a positive cosine): project with a KD-tree over the vertices
MIN_PATH_COSINE = 0.2


def _no_intervals() -> NDArray[np.float64]:
    return np.zeros((0, 2))


def _no_knots() -> NDArray[np.float64]:
    return np.zeros(0)


@dataclass(frozen=True)
class RowPass:
    """One row pass.

    Attributes
    ----------
    row_id : pass number in time order, from 0.
    t_start, t_end : time span, seconds.
    path_s : (P,) float64, arc length of the resampled smoothed path, metres from 0.
    path_xy : (P, 2) float64, the smoothed path (survey frame relative to the survey origin).
    heading : median yaw of the vehicle over the pass (where it faces), radians: its mean
        heading, for direction of travel and gear; along a bend the local direction is the
        path's tangent (:meth:`tangent`).
    gear : +1 if it moved forward (along its yaw), -1 in reverse gear.
    stops : (K, 2) float64, [start, end] times of the stops inside the pass, seconds; their
        points belong to no pass.
    knot_time, knot_index : (M,) float64, times of the trajectory poses the path was built
        from and the (fractional) path vertex each lies at; empty when unknown.
    """

    row_id: int
    t_start: float
    t_end: float
    path_s: NDArray[np.float64]
    path_xy: NDArray[np.float64]
    heading: float
    gear: int
    stops: NDArray[np.float64] = field(default_factory=_no_intervals)
    knot_time: NDArray[np.float64] = field(default_factory=_no_knots)
    knot_index: NDArray[np.float64] = field(default_factory=_no_knots)

    @property
    def length_m(self) -> float:
        return float(self.path_s[-1])

    def sensor_normal(
        self, sensor_side: int, s: NDArray[np.float64] | None = None
    ) -> NDArray[np.float64]:
        """Unit vector from the vehicle towards the sensor side (right of the yaw for +1).

        Without ``s``: (2,), of the pass's mean heading. With ``s`` (K,) metres along the path:
        (K, 2), the local normal of the path there (the one :func:`row_coordinates` measures
        ``lateral`` along).
        """
        if s is None:
            right = np.array([np.sin(self.heading), -np.cos(self.heading)])
            return right * sensor_side
        t = self.tangent(s)
        return (sensor_side * self.gear) * np.column_stack([t[:, 1], -t[:, 0]])

    def tangent(self, s: NDArray[np.float64]) -> NDArray[np.float64]:
        """(K, 2) unit tangent of the smoothed path (direction of travel) at ``s`` (K,) metres,
        interpolated between the path's vertices; constant beyond its ends."""
        s = np.asarray(s, dtype=np.float64)
        tang = _path_tangents(self)
        t = np.column_stack(
            [np.interp(s, self.path_s, tang[:, 0]), np.interp(s, self.path_s, tang[:, 1])]
        )
        return t / np.linalg.norm(t, axis=1, keepdims=True)

    def to_xy(
        self, s: NDArray[np.float64], lateral: NDArray[np.float64], sensor_side: int
    ) -> NDArray[np.float64]:
        """Map along-row / lateral coordinates back to the survey frame, (K, 2).

        The inverse of :func:`row_coordinates`: the path point at arc length ``s`` (continued
        along the end tangents beyond the ends), moved ``lateral`` along the local normal.
        """
        s = np.asarray(s, dtype=np.float64)
        lateral = np.asarray(lateral, dtype=np.float64)
        tang = self.tangent(s)
        c = np.column_stack(
            [
                np.interp(s, self.path_s, self.path_xy[:, 0]),
                np.interp(s, self.path_s, self.path_xy[:, 1]),
            ]
        )
        over = s - np.clip(s, self.path_s[0], self.path_s[-1])
        c += over[:, None] * tang
        normal = (sensor_side * self.gear) * np.column_stack([tang[:, 1], -tang[:, 0]])
        return c + lateral[:, None] * normal


def _smooth(values: NDArray[np.float64], window: int) -> NDArray[np.float64]:
    if window <= 1:
        return values
    return uniform_filter1d(values, size=window, mode="nearest")


@dataclass(frozen=True)
class _Motion:
    """Per trajectory sample (M,): what the pass finder looks at."""

    yaw: NDArray[np.float64]  # unwrapped
    yaw_smooth: NDArray[np.float64]  # unwrapped, over heading_smoothing_s
    travelled: NDArray[np.float64]  # metres of path from the first sample
    straight: NDArray[np.bool_]  # not turning (by the yaw rate)
    gear: NDArray[np.int8]  # +1 / -1 moving along / against the yaw, 0 too slow to tell
    stopped: NDArray[np.bool_]  # inside a stop (>= stop_min_s below min_speed_m_s)


def _motion(traj: Trajectory, cfg: RowConfig) -> _Motion:
    t = traj.time
    xy = traj.xyz[:, :2]
    dt = float(np.median(np.diff(t)))
    win = max(1, int(round(cfg.heading_smoothing_s / dt)))
    yaw = np.unwrap(traj.yaw)
    yaw_smooth = _smooth(yaw, win)
    yaw_rate = np.gradient(yaw_smooth, t)
    vel = np.gradient(xy, t, axis=0)
    smooth_vel = np.column_stack([_smooth(vel[:, 0], win), _smooth(vel[:, 1], win)])
    along = smooth_vel[:, 0] * np.cos(yaw) + smooth_vel[:, 1] * np.sin(yaw)
    gear = np.where(along > cfg.min_speed_m_s, 1, np.where(along < -cfg.min_speed_m_s, -1, 0))
    # Stops on a shorter window than the heading's: a 2 s stop must not be smoothed away.
    win_stop = max(1, int(round(0.5 * cfg.stop_min_s / dt)))
    speed = np.hypot(_smooth(vel[:, 0], win_stop), _smooth(vel[:, 1], win_stop))
    stopped = np.zeros(t.shape[0], dtype=bool)
    for a, b in _runs(speed < cfg.min_speed_m_s):
        if t[b - 1] - t[a] >= cfg.stop_min_s:
            stopped[a:b] = True
    straight = np.abs(yaw_rate) < cfg.max_yaw_rate_rad_s
    travelled = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
    return _Motion(
        yaw=yaw,
        yaw_smooth=yaw_smooth,
        travelled=travelled,
        straight=straight,
        gear=gear.astype(np.int8),
        stopped=stopped,
    )


def find_row_passes(traj: Trajectory, cfg: RowConfig) -> list[RowPass]:
    """Split a trajectory into row passes by its heading and its motion (paper 3.1).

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
    mo = _motion(traj, cfg)
    yaw = mo.yaw
    # Straight runs in one gear; stops and slow stretches (gear 0) break them.
    label = np.where(mo.straight & ~mo.stopped, mo.gear, 0).astype(np.int8)
    pieces: list[tuple[int, int]] = []
    for g in (-1, 1):
        pieces.extend(_runs(label == g))
    # A gap in the poses longer than a stop hides what the vehicle did: break there too.
    gaps = np.flatnonzero(np.diff(t) > cfg.stop_min_s) + 1
    pieces = [piece for a, b in pieces for piece in _cut(a, b, gaps)]
    # A turn driven too slowly for the yaw rate to show still bends tighter than a row does.
    pieces = [piece for a, b in pieces for piece in _without_bends(a, b, mo, cfg)]
    pieces.sort()
    # Runs broken only by a wobble or a stop are one pass: same gear, the heading on both sides
    # agrees, and the path goes on where it left off (not in the next alley, not backwards).
    runs: list[tuple[int, int]] = []
    for a, b in pieces:
        if runs and _continues(runs[-1], (a, b), label, mo, xy, cfg):
            runs[-1] = (runs[-1][0], b)
        else:
            runs.append((a, b))
    passes: list[RowPass] = []
    for i0, i1 in runs:
        geared = label[i0:i1][label[i0:i1] != 0]
        if geared.size == 0:
            continue  # only the slow or turning stretch between two joined runs
        moving = ~mo.stopped[i0:i1]
        seg_xy = xy[i0:i1][moving]
        if seg_xy.shape[0] < 3:
            continue
        step = np.hypot(*np.diff(seg_xy, axis=0).T)
        if step.sum() < cfg.min_row_length_m:
            continue
        heading = float(np.median(yaw[i0:i1]))
        gear = int(geared[0])
        path_s, path_xy, knot_index = _smoothed_path(seg_xy, cfg)
        passes.append(
            RowPass(
                row_id=len(passes),
                t_start=float(t[i0]),
                t_end=float(t[i1 - 1]),
                path_s=path_s,
                path_xy=path_xy,
                heading=float(np.arctan2(np.sin(heading), np.cos(heading))),
                gear=gear,
                stops=np.array([(t[i0 + c], t[i0 + d - 1]) for c, d in _runs(~moving)]).reshape(
                    -1, 2
                ),
                knot_time=t[i0:i1][moving].copy(),
                knot_index=knot_index,
            )
        )
    return passes


def _continues(
    prev: tuple[int, int],
    nxt: tuple[int, int],
    label: NDArray[np.int8],
    mo: _Motion,
    xy: NDArray[np.float64],
    cfg: RowConfig,
) -> bool:
    """Whether run ``nxt`` goes on from run ``prev``: one pass, only a wobble or a stop between.

    The headings compared are those where the runs meet (over ``bend_window_m`` of travel at the
    end of ``prev`` and the start of ``nxt``): along a bend, the runs' median headings differ.
    """
    (a0, b0), (a1, b1) = prev, nxt
    if label[b0 - 1] != label[a1]:
        return False  # the motion reversed: a gear change
    s = mo.travelled
    e0 = int(np.searchsorted(s[a0:b0], s[b0 - 1] - cfg.bend_window_m, side="left"))
    e1 = int(np.searchsorted(s[a1:b1], s[a1] + cfg.bend_window_m, side="right"))
    heading = float(np.median(mo.yaw[a0 + min(e0, b0 - a0 - 1) : b0]))
    if abs(float(np.median(mo.yaw[a1 : a1 + max(e1, 1)])) - heading) >= (
        cfg.max_heading_deviation_rad
    ):
        return False
    travel = label[a1] * np.array([np.cos(heading), np.sin(heading)])
    gap = xy[a1] - xy[b0 - 1]
    sideways = abs(float(gap[0] * travel[1] - gap[1] * travel[0]))
    onwards = float(gap @ travel)
    return sideways <= cfg.join_max_lateral_m and onwards >= -cfg.join_max_lateral_m


def _without_bends(a: int, b: int, mo: _Motion, cfg: RowConfig) -> list[tuple[int, int]]:
    """The index range [a, b) less its samples where the path bends like a turn.

    A sample bends like a turn where the (smoothed) heading changes by more than
    ``bend_window_m / min_bend_radius_m`` over the ``bend_window_m`` of travel centred on it
    (clipped to the range: near its ends a bend must be tighter to count). Over a window of
    metres, not seconds, the test holds at any speed; a row bending gently (150 m) changes its
    heading by a fraction of that, a headland turn (2-4 m) by many times it.
    """
    s = mo.travelled[a:b]
    half = 0.5 * cfg.bend_window_m
    lo = np.searchsorted(s, s - half, side="left")
    hi = np.searchsorted(s, s + half, side="right") - 1
    yaw = mo.yaw_smooth[a:b]
    bend = np.abs(yaw[hi] - yaw[lo]) > cfg.bend_window_m / cfg.min_bend_radius_m
    if not bend.any():
        return [(a, b)]
    return [(a + c, a + d) for c, d in _runs(~bend)]


def _cut(a: int, b: int, at: NDArray[np.int64]) -> list[tuple[int, int]]:
    """Split the index range [a, b) before each index of ``at`` inside it."""
    inner = at[(at > a) & (at < b)].tolist()
    edges = [a, *inner, b]
    return list(zip(edges[:-1], edges[1:], strict=True))


def _runs(mask: NDArray[np.bool_]) -> list[tuple[int, int]]:
    """Half-open index ranges where ``mask`` is True."""
    padded = np.concatenate([[False], mask, [False]])
    edges = np.flatnonzero(np.diff(padded.astype(np.int8)))
    return list(zip(edges[0::2].tolist(), edges[1::2].tolist(), strict=True))


def _smoothed_path(
    xy: NDArray[np.float64], cfg: RowConfig
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Resample a path at even arc length and smooth it.

    Returns
    -------
    s : (P,) arc length of the smoothed path, metres.
    path : (P, 2) the smoothed path.
    index : (M,) fractional path vertex of each input sample (resampling keeps vertex order).
    """
    step = np.hypot(*np.diff(xy, axis=0).T)
    keep = np.concatenate([[True], step > 1e-6])
    s_all = np.concatenate([[0.0], np.cumsum(np.where(step > 1e-6, step, 0.0))])
    xy = xy[keep]
    s_raw = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
    n = max(2, int(np.ceil(s_raw[-1] / cfg.path_step_m)) + 1)
    s_even = np.linspace(0.0, s_raw[-1], n)
    res = np.column_stack([np.interp(s_even, s_raw, xy[:, 0]), np.interp(s_even, s_raw, xy[:, 1])])
    win = max(1, int(round(cfg.path_smoothing_m / cfg.path_step_m)) | 1)
    if win < n:
        # Smooth the deviation from the chord so the ends are not pulled inwards. A bend's
        # sweep away from the chord (a quadratic and a cubic in arc length that vanish at the
        # ends) is fitted first and only the rest smoothed: padded with its end values beyond
        # the ends, a bend would flatten into a kink over the last metres.
        frac = s_even / s_even[-1]
        chord = res[0] + frac[:, None] * (res[-1] - res[0])
        dev = res - chord
        hump = frac * (1.0 - frac)
        basis = np.column_stack([hump, hump * (2.0 * frac - 1.0)])
        trend = basis @ np.linalg.lstsq(basis, dev, rcond=None)[0]
        rest = dev - trend
        res = chord + trend + np.column_stack([_smooth(rest[:, 0], win), _smooth(rest[:, 1], win)])
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(res, axis=0).T))])
    index = s_all / s_all[-1] * (n - 1) if s_all[-1] > 0 else np.zeros_like(s_all)
    return s, res, index


def pass_points(gps_time: NDArray[np.float64], rows: list[RowPass]) -> NDArray[np.int64]:
    """Row pass of every point by its time stamp; -1 for points of turns and stops. Shape (N,)."""
    out = np.full(gps_time.shape[0], -1, dtype=np.int64)
    if not rows:
        return out
    starts = np.array([r.t_start for r in rows])
    ends = np.array([r.t_end for r in rows])
    k = np.searchsorted(starts, gps_time, side="right") - 1
    ok = k >= 0
    ok[ok] &= gps_time[ok] <= ends[k[ok]]
    out[ok] = k[ok]
    stops = [r.stops for r in rows if r.stops.size]
    if stops:
        iv = np.concatenate(stops)
        j = np.searchsorted(iv[:, 0], gps_time, side="right") - 1
        inside = j >= 0
        inside[inside] &= gps_time[inside] <= iv[j[inside], 1]
        out[inside] = -1
    return out


def pass_point_indices(
    gps_time: NDArray[np.float64], rows: list[RowPass]
) -> list[NDArray[np.int64]]:
    """Indices of each pass's points (as :func:`pass_points`), in file order; one array per pass.

    Points in time order (the contract's survey) are cut by binary search on their times, with
    no pass over all points; others fall back to :func:`pass_points`.
    """
    gps_time = np.ascontiguousarray(gps_time)
    n = gps_time.shape[0]
    if n == 0 or not bool(np.all(gps_time[1:] >= gps_time[:-1])):
        which = pass_points(gps_time, rows)
        order = np.argsort(which, kind="stable")
        bounds = np.searchsorted(which[order], np.arange(len(rows) + 1))
        return [order[bounds[k] : bounds[k + 1]] for k in range(len(rows))]
    out = []
    for r in rows:
        lo = int(np.searchsorted(gps_time, r.t_start, side="left"))
        hi = int(np.searchsorted(gps_time, r.t_end, side="right"))
        idx = np.arange(lo, hi, dtype=np.int64)
        for t0, t1 in r.stops:
            a = int(np.searchsorted(gps_time, t0, side="left"))
            b = int(np.searchsorted(gps_time, t1, side="right"))
            idx = idx[(idx < a) | (idx >= b)]
        out.append(idx)
    return out


def path_yaw_near(
    path_xy: NDArray[np.float64], gear: int, xy: NDArray[np.float64], reach: int = 4
) -> NDArray[np.float64]:
    """The vehicle's yaw where a pass's path passes nearest each of some points, radians.

    Parameters
    ----------
    path_xy : (P, 2) float64, a pass's smoothed path in scanning order (any frame).
    gear : the pass's gear: in reverse (-1) the vehicle faces against its travel.
    xy : (K, 2) float64, points in the same frame (e.g. trunks of the pass).
    reach : the direction is that of the chord between the path vertices this many either
        side of the nearest (clamped at the ends).

    Returns
    -------
    (K,) float64: along a curved row, the local heading, not the pass's mean.
    """
    from scipy.spatial import cKDTree

    path_xy = np.asarray(path_xy, dtype=np.float64)
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    if xy.shape[0] == 0 or path_xy.shape[0] < 2:
        return np.zeros(xy.shape[0])
    _, k = cKDTree(path_xy).query(xy)
    last = path_xy.shape[0] - 1
    d = path_xy[np.minimum(k + reach, last)] - path_xy[np.maximum(k - reach, 0)]
    return np.arctan2(d[:, 1], d[:, 0]) + (np.pi if gear < 0 else 0.0)


def _path_tangents(row: RowPass) -> NDArray[np.float64]:
    tang = np.gradient(row.path_xy, row.path_s, axis=0)
    tang /= np.linalg.norm(tang, axis=1, keepdims=True)
    return tang


def _row_coordinates_kdtree(
    xy: NDArray[np.float64], row: RowPass, sensor_side: int
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The reference projection: nearest path vertex by a KD-tree over the path, then refined.

    Same returns as :func:`row_coordinates`; used where the pass has no time knots or its path
    bends too far for the bounded search, and as the oracle of the fast one in the tests.
    """
    from scipy.spatial import cKDTree

    path_s, path_xy = row.path_s, row.path_xy
    tang = _path_tangents(row)
    _, k = cKDTree(path_xy).query(xy, workers=-1)
    s = path_s[k]
    for _ in range(NEWTON_STEPS):
        cx = np.interp(s, path_s, path_xy[:, 0])
        cy = np.interp(s, path_s, path_xy[:, 1])
        tx = np.interp(s, path_s, tang[:, 0])
        ty = np.interp(s, path_s, tang[:, 1])
        # beyond an end the path goes on along its end tangent (np.interp clamps)
        over = s - np.clip(s, path_s[0], path_s[-1])
        s = s + (xy[:, 0] - cx - over * tx) * tx + (xy[:, 1] - cy - over * ty) * ty
    cx = np.interp(s, path_s, path_xy[:, 0])
    cy = np.interp(s, path_s, path_xy[:, 1])
    tx = np.interp(s, path_s, tang[:, 0])
    ty = np.interp(s, path_s, tang[:, 1])
    # Extrapolate linearly beyond the path ends (np.interp clamps).
    over = s - np.clip(s, path_s[0], path_s[-1])
    cx = cx + over * tx
    cy = cy + over * ty
    # Along the local normal (the tangent turned towards the sensor side: right of the yaw,
    # which is the travel direction times the gear), as RowPass.to_xy goes back.
    sign = float(sensor_side * row.gear)
    lateral = sign * ((xy[:, 0] - cx) * ty - (xy[:, 1] - cy) * tx) / np.sqrt(tx * tx + ty * ty)
    return s, lateral


def _path_cone(row: RowPass) -> tuple[NDArray[np.float64], float, float] | None:
    """The pass's travel direction (its chord) and the cosine / sine bounds of its segments'
    angles from it; None when the path bends too far (or is degenerate) for the bounded search."""
    chord = row.path_xy[-1] - row.path_xy[0]
    length = float(np.hypot(*chord))
    if length <= 0.0:
        return None
    d = chord / length
    seg = np.diff(row.path_xy, axis=0)
    seg_len = np.hypot(seg[:, 0], seg[:, 1])
    seg = seg[seg_len > 0] / seg_len[seg_len > 0, None]
    if seg.shape[0] == 0:
        return None
    cos = seg @ d
    sin = np.abs(seg[:, 0] * d[1] - seg[:, 1] * d[0])
    # A little slack for rounding: the bound must hold for the stored numbers.
    cos_min = float(cos.min()) - 1e-9
    sin_max = min(1.0, float(sin.max()) + 1e-9)
    if cos_min < MIN_PATH_COSINE:
        return None
    return d, cos_min, sin_max


#: one caller at a time in the numba-parallel kernel (numba's fallback threading layer,
#: workqueue, must not be entered concurrently)
_PARALLEL_KERNEL = threading.Lock()


def row_coordinates(
    xy: NDArray[np.float64],
    row: RowPass,
    sensor_side: int,
    gps_time: NDArray[np.float64] | None = None,
    parallel: bool = True,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Along-row ``s`` and ``lateral`` of points, by projection onto the smoothed path.

    Parameters
    ----------
    xy : (N, 2) float64 point positions (relative to the survey origin).
    row : the pass.
    sensor_side : +1 right, -1 left.
    gps_time : (N,) float64 point times, seconds; where given (and the pass has time knots),
        each point's search for its nearest path vertex starts at its scan's pose (a numba
        kernel, a few vertices per point), else a KD-tree over the path is used. Both give the
        same nearest vertex (up to ties) and the same refinement.
    parallel : the kernel on numba's threads (large passes), or in the calling thread alone
        (False: where passes are mapped side by side in threads, numba's threads would only
        contend with them, and with the LAZ decoding, for the same cores). Same numbers.

    Returns
    -------
    s : (N,) metres along the path (may lie slightly outside [0, length] at the ends).
    lateral : (N,) metres along the path's local normal, positive towards the sensor side.
    """
    cone = _path_cone(row) if gps_time is not None and row.knot_time.size >= 2 else None
    if cone is None or xy.shape[0] == 0:
        return _row_coordinates_kdtree(xy, row, sensor_side)
    from treeloc._rows_kernels import path_table, project_onto_path

    d, cos_min, sin_max = cone
    xy = np.asarray(xy, dtype=np.float64)
    path = path_table(row.path_s, row.path_xy, _path_tangents(row))
    kernel = project_onto_path.sized(xy.shape[0]) if parallel else project_onto_path.serial
    with _PARALLEL_KERNEL if kernel is project_onto_path.parallel else contextlib.nullcontext():
        return kernel(  # type: ignore[no-any-return]
            xy[:, 0],
            xy[:, 1],
            np.asarray(gps_time, dtype=np.float64),
            row.knot_time,
            row.knot_index,
            path,
            float(d[0]),
            float(d[1]),
            cos_min,
            sin_max,
            float(sensor_side * row.gear),
            NEWTON_STEPS,
        )


def _rising_runs(
    s: NDArray[np.float64],
    lateral: NDArray[np.float64],
    height: NDArray[np.float64],
    cfg: RowConfig,
) -> (
    tuple[
        NDArray[np.int64],
        NDArray[np.int64],
        NDArray[np.int64],
        NDArray[np.int64],
        NDArray[np.bool_],
        int,
    ]
    | None
):
    """The trunk band's hits, column by column, split into runs without a vertical gap.

    Returns ``(col_lat, col_s, hit, run, rising, n_s)``: per run its column (lateral window
    index, centred on ``0.5 + line_bin_m * col_lat``, and along-row index) and whether it rises
    over ``trunk_min_extent_m``; per copy of a hit (a hit lies in several overlapping lateral
    windows) its index in the input (``hit``) and its run (``run``). None without any hit.
    """
    near, far = 0.5, cfg.line_search_max_m
    step = cfg.line_bin_m
    lo, hi = cfg.trunk_band_m
    m = np.flatnonzero((lateral > near) & (lateral < far) & (height >= lo) & (height < hi))
    if m.size == 0:
        return None
    widen = max(int(round(cfg.trunk_column_width_m / step)), 1)
    lat_bin = np.floor((lateral[m] - near) / step).astype(np.int64)
    s_bin = np.floor((s[m] - s[m].min()) / cfg.trunk_column_length_m).astype(np.int64)
    n_s = int(s_bin.max()) + 1
    # Each hit belongs to the ``widen`` columns whose window covers it: column c covers the
    # bins c - widen // 2 ... c + (widen - 1) // 2 and is centred on bin c.
    shifts = np.arange(widen) - (widen - 1) // 2
    col_lat = (lat_bin[None, :] + shifts[:, None]).ravel()
    hh = np.tile(height[m], widen)
    col_s = np.tile(s_bin, widen)
    hit = np.tile(m, widen)
    col = col_lat * n_s + col_s
    from treeloc._rows_kernels import lexsort_int_float

    order = lexsort_int_float(col, hh)  # np.lexsort((hh, col)), ~4x faster
    col, hh, col_lat, col_s, hit = col[order], hh[order], col_lat[order], col_s[order], hit[order]
    centre = near + step * col_lat
    max_gap = np.maximum(cfg.trunk_max_gap_m, cfg.trunk_max_gap_per_m * centre)
    start = np.ones(col.size, dtype=bool)
    start[1:] = (col[1:] != col[:-1]) | (np.diff(hh) > max_gap[1:])
    first = np.flatnonzero(start)
    last = np.r_[first[1:], col.size] - 1
    rising = hh[last] - hh[first] >= cfg.trunk_min_extent_m
    run = np.cumsum(start) - 1
    return col_lat[first], col_s[first], hit, run, rising, n_s


def on_trunk_columns(
    s: NDArray[np.float64],
    lateral: NDArray[np.float64],
    height: NDArray[np.float64],
    cfg: RowConfig | None = None,
) -> NDArray[np.bool_]:
    """Per hit: does it lie on a column whose hits rise like a trunk's? (See trunk_counts.)"""
    cfg = cfg or RowConfig()
    out = np.zeros(np.shape(s), dtype=bool)
    runs = _rising_runs(s, lateral, height, cfg)
    if runs is not None:
        _lat, _s, hit, run, rising, _n = runs
        out[hit[rising[run]]] = True
    return out


def trunk_counts(
    s: NDArray[np.float64],
    lateral: NDArray[np.float64],
    height: NDArray[np.float64],
    cfg: RowConfig | None = None,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """How many trunks stand at each lateral offset: ``(centres, counts)``.

    A trunk is narrow, vertical and continuous from the ground: in a column of the pass (a
    short stretch along the row by a narrow lateral window) it leaves hits that rise without a
    gap through the trunk band. Low branches, sprouts and weeds leave hits scattered in height
    and in lateral. The trunk columns at one lateral offset are grouped along the row; a run
    no longer than a trunk is wide counts as one trunk, longer runs (a skirt of branches, a
    hedge, a wall) do not count. The allowed gap between successive hits grows with the range,
    as the beams spread.
    """
    cfg = cfg or RowConfig()
    near, far = 0.5, cfg.line_search_max_m
    n_bins = max(int(np.ceil((far - near) / cfg.line_bin_m)), 1)
    centres = near + cfg.line_bin_m * np.arange(n_bins, dtype=np.float64)
    runs = _rising_runs(s, lateral, height, cfg)
    if runs is None:
        return centres, np.zeros(n_bins)
    col_lat, col_s, _hit, _run, rising, n_s = runs
    col_lat, col_s = col_lat[rising], col_s[rising]
    ok = (col_lat >= 0) & (col_lat < n_bins)
    trunk = np.zeros((n_bins, n_s), dtype=bool)
    trunk[col_lat[ok], col_s[ok]] = True
    # A column missed between two trunk columns (a hit lost) does not split a trunk.
    trunk[:, 1:-1] |= trunk[:, :-2] & trunk[:, 2:]
    edges = np.diff(np.pad(trunk, ((0, 0), (1, 1))).astype(np.int8), axis=1)
    run_lat, run_start = np.nonzero(edges == 1)
    _, run_stop = np.nonzero(edges == -1)
    narrow = (run_stop - run_start) * cfg.trunk_column_length_m <= cfg.trunk_max_width_m
    return centres, np.bincount(run_lat[narrow], minlength=n_bins).astype(np.float64)


def estimate_line_offset(
    s: NDArray[np.float64],
    lateral: NDArray[np.float64],
    height: NDArray[np.float64],
    cfg: RowConfig | None = None,
) -> float:
    """Lateral offset of the scanned line of trees: the trunk line, from the data.

    Trees are planted on a line, so their trunks share one lateral offset: the trunk count of
    :func:`trunk_counts` peaks there, while low canopy, whose near face wanders from tree to
    tree, neither rises like a trunk nor stays at one offset. Of the peaks holding at least
    ``line_peak_fraction`` of the strongest, the nearest is taken: the next line's trunks, seen
    through gaps, are farther. Where no trunk line is seen, the peak of the canopy hits
    (1.5-4 m) stands in.
    """
    cfg = cfg or RowConfig()
    centres, counts = trunk_counts(s, lateral, height, cfg)
    near, far = 0.5, cfg.line_search_max_m
    if counts.max() >= cfg.line_min_trunks:
        return float(centres[_nearest_strong_peak(counts, cfg.line_peak_fraction)])
    sel = (lateral > near) & (lateral < far)
    lo, hi = cfg.canopy_band_m
    m = sel & (height > lo) & (height < hi)
    if np.count_nonzero(m) >= cfg.line_min_hits:
        hist, edges = np.histogram(lateral[m], bins=np.arange(near, far + 1e-9, cfg.line_bin_m))
        peak = _nearest_strong_peak(hist.astype(np.float64), cfg.line_peak_fraction)
        return float(0.5 * (edges[peak] + edges[peak + 1]))
    return float(np.median(lateral[sel])) if np.any(sel) else cfg.default_line_offset_m


def _nearest_strong_peak(values: NDArray[np.float64], fraction: float) -> int:
    """Index of the nearest local maximum (3-bin smoothed) holding ``fraction`` of the top."""
    smooth = uniform_filter1d(values, 3)
    is_peak = (smooth >= np.roll(smooth, 1)) & (smooth >= np.roll(smooth, -1))
    is_peak &= smooth >= fraction * smooth.max()
    return int(np.flatnonzero(is_peak)[0])
