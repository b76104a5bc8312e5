"""The vehicle: a route of row passes joined by headland U-turns, a smooth speed profile,
lateral/yaw wobble, and roll/pitch from the terrain. All in the site frame (see :mod:`.orchard`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from treeloc.simulate.config import Gear, VehicleConfig
from treeloc.simulate.orchard import Orchard

PATH_STEP_M = 0.05


@dataclass(frozen=True)
class PassPlan:
    """One row pass: drive alley ``alley`` with the vehicle facing ``heading`` (+1 = +u).

    ``motion`` is +1/-1 along u (opposite to ``heading`` in reverse gear); ``u_from`` and
    ``u_to`` are where the straight part starts and ends. The LiDAR (right side) sees ``line``.
    """

    alley: int
    heading: int
    gear: Gear
    u_from: float
    u_to: float

    @property
    def motion(self) -> int:
        return int(np.sign(self.u_to - self.u_from))

    @property
    def line(self) -> int:
        return self.alley if self.heading > 0 else self.alley + 1

    @property
    def side(self) -> str:
        """Side of the line the vehicle is on, looking along increasing tree index."""
        return "left" if self.heading > 0 else "right"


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


@dataclass(frozen=True)
class Path:
    """Dense nominal path: xy (P,2) site frame, s (P,) arc length, pass id per sample (-1 = turn)."""

    xy: NDArray[np.float64]
    s: NDArray[np.float64]
    pass_id: NDArray[np.int32]
    reverse: NDArray[np.bool_]


def build_path(orch: Orchard, plans: list[PassPlan]) -> Path:
    """Alley centre lines joined by U-turn Bezier curves out into the headland (site frame).

    Laid out in the row frame (straight alleys), then bent with the orchard's lines."""
    alley_v = 0.5 * (orch.line_v[:-1] + orch.line_v[1:])
    pieces, ids, rev = [], [], []
    for i, p in enumerate(plans):
        v = alley_v[p.alley]
        n = int(np.ceil(abs(p.u_to - p.u_from) / PATH_STEP_M)) + 1
        seg = np.column_stack([np.linspace(p.u_from, p.u_to, n), np.full(n, v)])
        if i > 0:
            q = plans[i - 1]
            a = np.array([q.u_to, alley_v[q.alley]])
            b = np.array([p.u_from, v])
            dv = abs(b[1] - a[1])
            c = max(4.0 / 3.0 * dv / 2.0, 4.7) * q.motion
            turn = _bezier(a, a + [c, 0], b + [c, 0], b, PATH_STEP_M)[1:-1]
            pieces.append(turn)
            ids.append(np.full(len(turn), -1))
            rev.append(np.zeros(len(turn), bool))
        pieces.append(seg)
        ids.append(np.full(n, i))
        rev.append(np.full(n, p.gear is Gear.REVERSE))
    xy = orch.bend.to_site(np.concatenate(pieces))  # laid out in the row frame
    pid = np.concatenate(ids).astype(np.int32)
    reverse = np.concatenate(rev)
    d = np.hypot(*np.diff(xy, axis=0).T)
    keep = np.concatenate([[True], d > 1e-9])
    xy, pid, reverse = xy[keep], pid[keep], reverse[keep]
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
    # resample at a uniform step so noise and derivatives are well behaved
    su = np.arange(0.0, s[-1], PATH_STEP_M)
    idx = np.clip(np.searchsorted(s, su, side="right") - 1, 0, len(s) - 1)
    xyu = np.column_stack([np.interp(su, s, xy[:, 0]), np.interp(su, s, xy[:, 1])])
    return Path(xyu, su, pid[idx], reverse[idx])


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
    lat = cfg.lateral_wobble_m * smooth_noise(rng, s, (6.0, 40.0))
    tan = np.gradient(path.xy, s, axis=0)
    tan /= np.linalg.norm(tan, axis=1, keepdims=True)
    normal = np.column_stack([-tan[:, 1], tan[:, 0]])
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
    dt = np.diff(s) / (0.5 * (speed[1:] + speed[:-1]))
    t = t0 + np.concatenate([[0.0], np.cumsum(dt)])
    d = np.gradient(xy, s, axis=0)
    yaw = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    yaw = yaw + np.where(path.reverse, np.pi, 0.0)
    yaw = np.unwrap(yaw) + np.deg2rad(cfg.yaw_wobble_deg) * smooth_noise(rng, s, (3.0, 20.0))
    rn = np.deg2rad(cfg.vibration_deg) * smooth_noise(rng, s, (0.8, 4.0))
    pn = np.deg2rad(cfg.vibration_deg) * smooth_noise(rng, s, (0.8, 4.0))
    return Motion(s, t, xy, yaw, speed, path.pass_id, rn, pn)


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
    """Sensor pose at times ``t``: on the terrain, tilted by its slope, LiDAR ``mount_height_m`` up."""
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
