"""Numba kernels that place sensor returns in the odometry frame at their own times.

For a return at time ``t`` between body poses ``k`` and ``k+1`` (times ``t_k <= t <= t_k+1``,
``a = (t - t_k) / (t_k+1 - t_k)``):

* body position ``x(t) = x_k + a (x_k+1 - x_k)`` (linear);
* body orientation ``q(t) = q_k exp(a w_k / 2)``, ``w_k`` the rotation vector of
  ``q_k^-1 q_k+1`` (slerp, the same as ``scipy.spatial.transform.Slerp``);
* the point ``p = x(t) + q(t) (M p_sensor + m)`` with the mounting ``(M, m)``.

One pass over the returns, no temporaries: a LaserScan return is decoded (validity, angle, time)
and placed in the same loop. The per-interval table (start position, displacement, start
quaternion, rotation vector) is built once per bag by :func:`pose_table` with scipy.
"""

from __future__ import annotations

import numba as nb
import numpy as np
from numpy.typing import NDArray


def pose_table(
    time: NDArray[np.float64], xyz: NDArray[np.float64], quat: NDArray[np.float64]
) -> NDArray[np.float64]:
    """(M-1, 13) per-interval rows: ``x_k`` (3), ``x_k+1 - x_k`` (3), ``q_k`` (4, xyzw), ``w_k``
    (3)."""
    from scipy.spatial.transform import Rotation

    rot = Rotation.from_quat(quat)
    step = (rot[:-1].inv() * rot[1:]).as_rotvec()
    return np.ascontiguousarray(
        np.column_stack([xyz[:-1], np.diff(xyz, axis=0), rot.as_quat()[:-1], step])
    )


@nb.njit(cache=True, inline="always")
def _interval(pose_t, t, k):
    """Index k with pose_t[k] <= t <= pose_t[k+1] (k = the previous answer, checked first)."""
    m = pose_t.shape[0] - 2
    if k <= m and pose_t[k] <= t and (t < pose_t[k + 1] or k == m):
        return k
    k = np.searchsorted(pose_t, t, side="right") - 1
    if k < 0:
        return 0
    if k > m:
        return m
    return k


@nb.njit(cache=True, inline="always")
def _place(pose_t, table, k, t, bx, by, bz, origin, out, j):
    """Write the odometry-frame point of body-frame (bx, by, bz) at time t into out[j]."""
    row = table[k]
    a = (t - pose_t[k]) / (pose_t[k + 1] - pose_t[k])
    hx = 0.5 * a * row[10]
    hy = 0.5 * a * row[11]
    hz = 0.5 * a * row[12]
    ang = np.sqrt(hx * hx + hy * hy + hz * hz)
    s = np.sin(ang) / ang if ang > 1e-12 else 1.0
    dx, dy, dz, dw = hx * s, hy * s, hz * s, np.cos(ang)
    ax, ay, az, aw = row[6], row[7], row[8], row[9]
    qx = aw * dx + ax * dw + ay * dz - az * dy
    qy = aw * dy - ax * dz + ay * dw + az * dx
    qz = aw * dz + ax * dy - ay * dx + az * dw
    qw = aw * dw - ax * dx - ay * dy - az * dz
    # v' = v + w t + u x t, t = 2 u x v
    tx = 2.0 * (qy * bz - qz * by)
    ty = 2.0 * (qz * bx - qx * bz)
    tz = 2.0 * (qx * by - qy * bx)
    out[j, 0] = bx + qw * tx + (qy * tz - qz * ty) + row[0] + a * row[3] - origin[0]
    out[j, 1] = by + qw * ty + (qz * tx - qx * tz) + row[1] + a * row[4] - origin[1]
    out[j, 2] = bz + qw * tz + (qx * ty - qy * tx) + row[2] + a * row[5] - origin[2]


@nb.njit(cache=True)
def place_laser_scans(
    stamp,
    angle_min,
    angle_inc,
    time_inc,
    range_min,
    range_max,
    start,
    ranges,
    pose_t,
    table,
    mount_r,
    mount_t,
    origin,
):
    """Place LaserScan returns.

    Parameters
    ----------
    stamp, angle_min, angle_inc, time_inc, range_min, range_max : (S,) float64 per scan.
    start : (S + 1,) int64 offsets of each scan's beams in ``ranges`` (N,) float32.
    pose_t : (M,) float64 s; table : (M-1, 13) from :func:`pose_table`.
    mount_r, mount_t : (3, 3), (3,) the sensor's pose in the body frame.
    origin : (3,) subtracted from the output.

    Returns
    -------
    xyz : (n, 3) float64; t : (n,) float64; no_return : beams inf/NaN/out of range;
    outside : returns outside the poses' time span.
    """
    n = ranges.shape[0]
    out = np.empty((n, 3))
    out_t = np.empty(n)
    t_lo, t_hi = pose_t[0], pose_t[-1]
    j = 0
    k = 0
    no_return = 0
    outside = 0
    for s in range(stamp.shape[0]):
        for i in range(start[s + 1] - start[s]):
            r = np.float64(ranges[start[s] + i])
            if not (r >= range_min[s] and r <= range_max[s] and r > 0.0):  # NaN fails every test
                no_return += 1
                continue
            t = stamp[s] + i * time_inc[s]
            if t < t_lo or t > t_hi:
                outside += 1
                continue
            th = angle_min[s] + i * angle_inc[s]
            lx = r * np.cos(th)
            ly = r * np.sin(th)
            bx = mount_r[0, 0] * lx + mount_r[0, 1] * ly + mount_t[0]
            by = mount_r[1, 0] * lx + mount_r[1, 1] * ly + mount_t[1]
            bz = mount_r[2, 0] * lx + mount_r[2, 1] * ly + mount_t[2]
            k = _interval(pose_t, t, k)
            _place(pose_t, table, k, t, bx, by, bz, origin, out, j)
            out_t[j] = t
            j += 1
    return out[:j].copy(), out_t[:j].copy(), no_return, outside


@nb.njit(cache=True)
def place_points(local, t_in, pose_t, table, mount_r, mount_t, origin):
    """Place (n, 3) sensor-frame points at times (n,); returns (xyz, t, outside) as
    :func:`place_laser_scans`."""
    n = local.shape[0]
    out = np.empty((n, 3))
    out_t = np.empty(n)
    t_lo, t_hi = pose_t[0], pose_t[-1]
    j = 0
    k = 0
    outside = 0
    for i in range(n):
        t = t_in[i]
        if not (t >= t_lo and t <= t_hi):
            outside += 1
            continue
        lx, ly, lz = local[i, 0], local[i, 1], local[i, 2]
        bx = mount_r[0, 0] * lx + mount_r[0, 1] * ly + mount_r[0, 2] * lz + mount_t[0]
        by = mount_r[1, 0] * lx + mount_r[1, 1] * ly + mount_r[1, 2] * lz + mount_t[1]
        bz = mount_r[2, 0] * lx + mount_r[2, 1] * ly + mount_r[2, 2] * lz + mount_t[2]
        k = _interval(pose_t, t, k)
        _place(pose_t, table, k, t, bx, by, bz, origin, out, j)
        out_t[j] = t
        j += 1
    return out[:j].copy(), out_t[:j].copy(), outside
