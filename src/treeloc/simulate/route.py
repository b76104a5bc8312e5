"""The vehicle: a route of row passes joined by headland U-turns, a smooth speed profile,
lateral/yaw wobble, and roll/pitch from the terrain. All in the site frame (see :mod:`.orchard`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from treeloc.simulate.config import Gear, VehicleConfig
from treeloc.simulate.orchard import Orchard

PATH_STEP_M = 0.05
#: braking into and pulling away from a stop, m/s^2
STOP_DECELERATION_M_S2 = 0.6
#: after a fold the vehicle retraces its own wobble over this distance, m
FOLD_RETRACE_M = 5.0


@dataclass(frozen=True)
class PassPlan:
    """One row pass: drive alley ``alley`` with the vehicle facing ``heading`` (+1 = +u).

    ``motion`` is +1/-1 along u (opposite to ``heading`` in reverse gear); ``u_from`` and
    ``u_to`` are where the straight part starts and ends. The LiDAR, on the vehicle's right
    (``sensor_side`` +1) or left (-1), sees ``line``. A pass that starts where the previous one
    ended, in the same alley, follows it without a headland turn, after the vehicle has stood
    still for ``stop_s`` seconds (a stop, then on or back along the same side).
    """

    alley: int
    heading: int
    gear: Gear
    u_from: float
    u_to: float
    stop_s: float = 0.0
    sensor_side: int = 1

    @property
    def motion(self) -> int:
        return int(np.sign(self.u_to - self.u_from))

    @property
    def line(self) -> int:
        return self.alley if self.heading * self.sensor_side > 0 else self.alley + 1

    @property
    def side(self) -> str:
        """Side of the line the vehicle is on, looking along increasing tree index."""
        return "left" if self.heading * self.sensor_side > 0 else "right"

    def follows(self, prev: PassPlan) -> bool:
        """Whether this pass goes on from ``prev`` in the same alley, without a turn."""
        return self.alley == prev.alley and abs(self.u_from - prev.u_to) < 1e-9


def smooth_noise(
    rng: np.random.Generator, x: NDArray, wl: tuple[float, float], n: int = 6
) -> NDArray:
    """Zero-mean, unit-variance smooth random function of ``x`` (sum of sinusoids)."""
    out = np.zeros_like(x)
    for _ in range(n):
        k = 2 * np.pi / rng.uniform(*wl)
        out += np.sqrt(2.0 / n) * np.sin(k * x + rng.uniform(0, 2 * np.pi))
    return out


def _bezier(p0, p1, p2, p3, step):
    hull = np.linalg.norm(p1 - p0) + np.linalg.norm(p2 - p1) + np.linalg.norm(p3 - p2)
    n = max(int(np.ceil(2 * hull / step)), 8)
    t = np.linspace(0, 1, n)[:, None]
    return (1 - t) ** 3 * p0 + 3 * (1 - t) ** 2 * t * p1 + 3 * (1 - t) * t**2 * p2 + t**3 * p3


def _no_stops() -> NDArray[np.float64]:
    return np.zeros(0)


@dataclass(frozen=True)
class Path:
    """Dense nominal path: xy (P,2) site frame, s (P,) arc length, pass id per sample (-1 = turn).

    ``stop_at_s`` (K,) are the arc lengths where the vehicle stands still for ``stop_s`` (K,)
    seconds (samples of the path, so the vehicle reaches them exactly); where the motion
    reverses there, the path folds back on itself.
    """

    xy: NDArray[np.float64]
    s: NDArray[np.float64]
    pass_id: NDArray[np.int32]
    reverse: NDArray[np.bool_]
    stop_at_s: NDArray[np.float64] = field(default_factory=_no_stops)
    stop_s: NDArray[np.float64] = field(default_factory=_no_stops)


def build_path(orch: Orchard, plans: list[PassPlan]) -> Path:
    """Alley centre lines joined by U-turn Bezier curves out into the headland (site frame).

    Laid out in the row frame (straight alleys), then bent with the orchard's lines."""
    alley_v = 0.5 * (orch.line_v[:-1] + orch.line_v[1:])
    pieces, ids, rev = [], [], []
    stop_index: list[tuple[int, float]] = []  # (index into the concatenated samples, seconds)
    n_done = 0
    for i, p in enumerate(plans):
        v = alley_v[p.alley]
        n = int(np.ceil(abs(p.u_to - p.u_from) / PATH_STEP_M)) + 1
        seg = np.column_stack([np.linspace(p.u_from, p.u_to, n), np.full(n, v)])
        if i > 0 and p.follows(plans[i - 1]):
            # On from where the last pass stopped: no turn, its first sample is the stop.
            stop_index.append((n_done - 1, p.stop_s))
        elif i > 0:
            q = plans[i - 1]
            a = np.array([q.u_to, alley_v[q.alley]])
            b = np.array([p.u_from, v])
            dv = abs(b[1] - a[1])
            c = max(4.0 / 3.0 * dv / 2.0, 4.7) * q.motion
            turn = _bezier(a, a + [c, 0], b + [c, 0], b, PATH_STEP_M)[1:-1]
            pieces.append(turn)
            ids.append(np.full(len(turn), -1))
            rev.append(np.zeros(len(turn), bool))
            n_done += len(turn)
        pieces.append(seg)
        ids.append(np.full(n, i))
        rev.append(np.full(n, p.gear is Gear.REVERSE))
        n_done += n
    xy = orch.bend.to_site(np.concatenate(pieces))  # laid out in the row frame
    pid = np.concatenate(ids).astype(np.int32)
    reverse = np.concatenate(rev)
    d = np.hypot(*np.diff(xy, axis=0).T)
    keep = np.concatenate([[True], d > 1e-9])
    s_all = np.concatenate([[0.0], np.cumsum(np.where(keep[1:], d, 0.0))])
    stop_at = np.array([s_all[k] for k, _ in stop_index])
    stop_s = np.array([sec for _, sec in stop_index])
    stop_raw = np.cumsum(keep)[[k for k, _ in stop_index]] - 1
    xy, pid, reverse = xy[keep], pid[keep], reverse[keep]
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
    # resample at a uniform step so noise and derivatives are well behaved (stops are samples)
    su = np.union1d(np.arange(0.0, s[-1], PATH_STEP_M), stop_at)
    idx = np.clip(np.searchsorted(s, su, side="right") - 1, 0, len(s) - 1)
    # just past a stop the samples belong to the pass that follows it
    idx = np.where(np.isin(idx, stop_raw) & (su > s[idx]), np.minimum(idx + 1, len(s) - 1), idx)
    xyu = np.column_stack([np.interp(su, s, xy[:, 0]), np.interp(su, s, xy[:, 1])])
    return Path(xyu, su, pid[idx], reverse[idx], stop_at, stop_s)


@dataclass(frozen=True)
class Motion:
    """The vehicle's state along the path, sampled at the path's arc-length steps (P,)."""

    s: NDArray[np.float64]
    t: NDArray[np.float64]
    xy: NDArray[np.float64]
    yaw: NDArray[np.float64]
    speed: NDArray[np.float64]
    pass_id: NDArray[np.int32]
    roll_noise: NDArray[np.float64]
    pitch_noise: NDArray[np.float64]


def drive(path: Path, cfg: VehicleConfig, rng: np.random.Generator, t0: float) -> Motion:
    """Speed profile, wobble and yaw along the path; returns time at every path sample."""
    s = path.s
    stops = np.searchsorted(s, path.stop_at_s)  # sample index of each stop
    lat = cfg.lateral_wobble_m * smooth_noise(rng, s, (6.0, 40.0))
    tan = _derivative(path.xy, s, stops)
    tan /= np.linalg.norm(tan, axis=1, keepdims=True)
    # Where the path folds back (a stop, then the other way), the tangent flips: flip the
    # wobble's sign with it so the vehicle's lateral offset stays continuous, and let it retrace
    # the wobble it came along for a few metres, so its heading is continuous too.
    side = np.ones(len(s))
    for f in stops:
        if f + 1 < len(s) and float(tan[f] @ tan[f + 1]) < 0:
            side[f + 1 :] *= -1
            after = np.arange(f + 1, len(s))
            back = np.interp(2 * s[f] - s[after], s, lat)
            w = 0.5 + 0.5 * np.cos(np.pi * np.minimum((s[after] - s[f]) / FOLD_RETRACE_M, 1.0))
            lat[after] = w * back + (1 - w) * lat[after]
    normal = np.column_stack([-tan[:, 1], tan[:, 0]]) * side[:, None]
    xy = path.xy + lat[:, None] * normal
    vmin, vmax = cfg.speed_m_s
    speed = vmin + (vmax - vmin) * (0.5 + 0.5 * np.tanh(1.2 * smooth_noise(rng, s, (20.0, 120.0))))
    # slow down through turns and when reversing (a smoothed indicator, no speed steps)
    win = max(int(4.0 / PATH_STEP_M), 1)
    kern = np.ones(win) / win
    turn = np.convolve((path.pass_id < 0).astype(float), kern, mode="same")
    speed = speed * (1 - turn) + np.minimum(speed, cfg.turn_speed_m_s) * turn
    rev = np.convolve(path.reverse.astype(float), kern, mode="same")
    speed = speed * (1 - rev) + np.clip(0.5 * speed, vmin, cfg.reverse_speed_m_s) * rev
    for f in stops:
        # brake to a standstill at the stop and pull away from it (constant deceleration)
        speed = np.minimum(speed, np.sqrt(2.0 * STOP_DECELERATION_M_S2 * np.abs(s - s[f])))
    dt = np.diff(s) / (0.5 * (speed[1:] + speed[:-1]))
    t = t0 + np.concatenate([[0.0], np.cumsum(dt)])
    d = _derivative(xy, s, stops)
    yaw = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    yaw = yaw + np.where(path.reverse, np.pi, 0.0)
    yaw = np.unwrap(yaw) + np.deg2rad(cfg.yaw_wobble_deg) * smooth_noise(rng, s, (3.0, 20.0))
    rn = np.deg2rad(cfg.vibration_deg) * smooth_noise(rng, s, (0.8, 4.0))
    pn = np.deg2rad(cfg.vibration_deg) * smooth_noise(rng, s, (0.8, 4.0))
    motion = Motion(s, t, xy, yaw, speed, path.pass_id, rn, pn)
    return _with_stops(motion, stops, path.stop_s)


def _derivative(xy: NDArray, s: NDArray, stops: NDArray) -> NDArray[np.float64]:
    """d xy / d s (P,2); at a stop the one the vehicle arrives with (the path may fold there)."""
    d = np.gradient(xy, s, axis=0)
    for f in stops:
        if 0 < f < len(s) - 1:
            d[f] = (xy[f] - xy[f - 1]) / (s[f] - s[f - 1])
    return d


def _with_stops(motion: Motion, stops: NDArray, stop_s: NDArray) -> Motion:
    """Stand still at each stop: the stop's sample twice, ``stop_s`` apart in time.

    The second copy belongs to the pass that follows, so truth passes end and start at the stop.
    """
    waits = np.asarray(stop_s) > 0  # a stop of 0 s is a turning point, passed in an instant
    stops, stop_s = np.asarray(stops)[waits], np.asarray(stop_s)[waits]
    if len(stops) == 0:
        return motion
    t = motion.t.copy()
    for f, sec in zip(stops, stop_s, strict=True):
        t[f + 1 :] += sec
    at = np.asarray(stops) + 1
    t = np.insert(t, at, motion.t[stops] + np.cumsum(stop_s))
    pid = np.insert(motion.pass_id, at, motion.pass_id[np.minimum(at, len(motion.s) - 1)])

    def dup(a: NDArray) -> NDArray:
        return np.insert(a, at, a[stops], axis=0)

    return Motion(
        dup(motion.s),
        t,
        dup(motion.xy),
        dup(motion.yaw),
        np.insert(motion.speed, at, 0.0),
        pid,
        dup(motion.roll_noise),
        dup(motion.pitch_noise),
    )


def rotation(roll: NDArray, pitch: NDArray, yaw: NDArray) -> NDArray[np.float64]:
    """(n,3,3) vehicle-to-world rotations ``Rz(yaw) Ry(pitch) Rx(roll)``."""
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    R = np.empty(roll.shape + (3, 3))
    R[..., 0, 0] = cy * cp
    R[..., 0, 1] = cy * sp * sr - sy * cr
    R[..., 0, 2] = cy * sp * cr + sy * sr
    R[..., 1, 0] = sy * cp
    R[..., 1, 1] = sy * sp * sr + cy * cr
    R[..., 1, 2] = sy * sp * cr - cy * sr
    R[..., 2, 0] = -sp
    R[..., 2, 1] = cp * sr
    R[..., 2, 2] = cp * cr
    return R


@dataclass(frozen=True)
class Poses:
    """Sensor poses at times ``t`` (n,): position (n,3) site frame, rpy (n,3), rotation (n,3,3)."""

    t: NDArray[np.float64]
    xyz: NDArray[np.float64]
    rpy: NDArray[np.float64]
    R: NDArray[np.float64]
    speed: NDArray[np.float64]
    pass_id: NDArray[np.int32]


def poses_at(motion: Motion, orch: Orchard, t: NDArray[np.float64], mount_height_m: float) -> Poses:
    """Sensor pose at times ``t``: on the terrain, tilted by its slope, LiDAR ``mount_height_m``
    up."""
    s = np.interp(t, motion.t, motion.s)
    x = np.interp(s, motion.s, motion.xy[:, 0])
    y = np.interp(s, motion.s, motion.xy[:, 1])
    yaw = np.interp(s, motion.s, motion.yaw)
    gu, gv = orch.terrain.gradient(x, y)
    fwd = gu * np.cos(yaw) + gv * np.sin(yaw)
    left = -gu * np.sin(yaw) + gv * np.cos(yaw)
    pitch = -np.arctan(fwd) + np.interp(s, motion.s, motion.pitch_noise)
    roll = np.arctan(left) + np.interp(s, motion.s, motion.roll_noise)
    R = rotation(roll, pitch, yaw)
    ground = np.column_stack([x, y, orch.terrain.height(x, y)])
    xyz = ground + R[:, :, 2] * mount_height_m
    speed = np.interp(s, motion.s, motion.speed)
    idx = np.clip(np.searchsorted(motion.s, s), 0, len(motion.s) - 1)
    return Poses(t, xyz, np.column_stack([roll, pitch, yaw]), R, speed, motion.pass_id[idx])
