"""Numba ray caster: a vertical 2D scan against ground, solid trunks/posts and porous foliage.

Foliage is a Beer-Lambert medium: inside clump ``k`` (an ellipsoid cut by up to four
half-spaces, the pruning cuts) a ray is stopped with rate
``extinction_k`` per metre. Where clumps overlap their rates add, which is exactly what
drawing one exponential free path per clump and keeping the earliest stop does (superposition
of independent Poisson processes), so rays pass through thin foliage and hit farther lines or
the ground. Random numbers come from a counter-based hash of (seed, scan, ray, primitive), so
results are identical whatever the thread count.

Per scan only the primitives near the scan plane are candidates: primitives are binned on a
2D grid (by bounding-sphere centre); the scan's footprint (sensor to max range on its right)
selects the grid cells, and each primitive there is kept only if its bounding sphere crosses
the plane.
"""

from __future__ import annotations

import numba as nb
import numpy as np
from numpy.typing import NDArray

NO_HIT = -2
GROUND_HIT = -1

_M1 = np.uint64(0x9E3779B97F4A7C15)
_M2 = np.uint64(0xBF58476D1CE4E5B9)
_M3 = np.uint64(0x94D049BB133111EB)


@nb.njit(cache=True, inline="always")
def _mix(x):
    x = x + _M1
    x = (x ^ (x >> np.uint64(30))) * _M2
    x = (x ^ (x >> np.uint64(27))) * _M3
    return x ^ (x >> np.uint64(31))


@nb.njit(cache=True, inline="always")
def _uniform(seed, a, b, c):
    """A uniform in (0, 1) from four integers (splitmix64 chain)."""
    h = _mix(np.uint64(seed))
    h = _mix(h ^ np.uint64(a))
    h = _mix(h ^ np.uint64(b))
    h = _mix(h ^ np.uint64(c))
    return (np.float64(h >> np.uint64(11)) + 0.5) * (1.0 / 9007199254740992.0)


@nb.njit(cache=True, inline="always")
def _ground(params, x, y):
    z = params[0] + params[1] * x + params[2] * y
    n = (params.shape[0] - 3) // 4
    for k in range(n):
        o = 3 + 4 * k
        z += params[o] * np.sin(params[o + 1] * x + params[o + 2] * y + params[o + 3])
    return z


@nb.njit(cache=True, inline="always")
def _ground_grad(params, x, y):
    gx = params[1]
    gy = params[2]
    n = (params.shape[0] - 3) // 4
    for k in range(n):
        o = 3 + 4 * k
        c = params[o] * np.cos(params[o + 1] * x + params[o + 2] * y + params[o + 3])
        gx += c * params[o + 1]
        gy += c * params[o + 2]
    return gx, gy


@nb.njit(cache=True)
def _ray_ground(params, lip, ox, oy, oz, dx, dy, dz, tmax):
    """First crossing of the ray with the height field (sphere tracing, then Newton)."""
    dxy = np.sqrt(dx * dx + dy * dy)
    lrate = abs(dz) + lip * dxy + 1e-9
    t = 0.0
    h = oz - _ground(params, ox, oy)
    if h <= 0.0:
        return 0.0
    for _ in range(400):
        if h < 2e-3:
            break
        t += h / lrate
        if t > tmax:
            return np.inf
        h = oz + t * dz - _ground(params, ox + t * dx, oy + t * dy)
    for _ in range(4):  # Newton on f(t) = z_ray - ground
        x = ox + t * dx
        y = oy + t * dy
        f = oz + t * dz - _ground(params, x, y)
        gx, gy = _ground_grad(params, x, y)
        fp = dz - gx * dx - gy * dy
        if fp >= -1e-12:
            break
        t -= f / fp
    if t > tmax:
        return np.inf
    return t


@nb.njit(cache=True, inline="always")
def _ray_ellipsoid(cx, cy, cz, ax, ay, az, cyaw, syaw, ox, oy, oz, dx, dy, dz):
    px = ox - cx
    py = oy - cy
    pz = oz - cz
    # rotate into the clump frame (yaw about z) and scale to the unit sphere
    lx = (cyaw * px + syaw * py) / ax
    ly = (-syaw * px + cyaw * py) / ay
    lz = pz / az
    ex = (cyaw * dx + syaw * dy) / ax
    ey = (-syaw * dx + cyaw * dy) / ay
    ez = dz / az
    a = ex * ex + ey * ey + ez * ez
    b = lx * ex + ly * ey + lz * ez
    c = lx * lx + ly * ly + lz * lz - 1.0
    disc = b * b - a * c
    if disc <= 0.0:
        return np.inf, -np.inf
    s = np.sqrt(disc)
    return (-b - s) / a, (-b + s) / a


@nb.njit(cache=True, inline="always")
def _ray_cylinder(cx, cy, zb, r, h, ox, oy, oz, dx, dy, dz):
    """Entry distance of a ray into a solid vertical cylinder (side or top/bottom cap)."""
    best = np.inf
    px = ox - cx
    py = oy - cy
    a = dx * dx + dy * dy
    if a > 1e-12:
        b = px * dx + py * dy
        c = px * px + py * py - r * r
        disc = b * b - a * c
        if disc > 0.0:
            t0 = (-b - np.sqrt(disc)) / a
            if t0 > 0.0:
                z = oz + t0 * dz
                if zb <= z <= zb + h:
                    best = t0
    if abs(dz) > 1e-12:
        for zc in (zb, zb + h):
            t = (zc - oz) / dz
            if 0.0 < t < best:
                x = px + t * dx
                y = py + t * dy
                if x * x + y * y <= r * r:
                    best = t
    return best


@nb.njit(cache=True, parallel=True)
def cast_scans(
    scan_pos,
    scan_rot,
    scan_index,
    ray_dirs,
    center,
    axes,
    yaw,
    kind,
    extinction,
    clip,
    bcenter,
    bradius,
    cell_start,
    cell_items,
    grid_origin,
    cell_m,
    nx,
    ny,
    terrain,
    lip,
    max_range,
    noise_sd,
    seed,
):
    """Cast every ray of every scan.

    Parameters
    ----------
    scan_pos : (S, 3) sensor positions (site frame); scan_rot : (S, 3, 3) sensor-to-site rotations.
    scan_index : (S,) int64 global scan numbers (for the random stream).
    ray_dirs : (J, 3) unit ray directions in the vehicle frame (x forward, y left, z up).
    center, axes, yaw, kind, extinction : primitives (see :mod:`.orchard`).
    clip : (K, C, 4) half-spaces ``n . p <= d`` each ellipsoid is cut to (``(0, 0, 0, 1)``:
        no cut); ignored for cylinders.
    bcenter, bradius : (K, 3), (K,) bounding spheres.
    cell_start, cell_items : CSR grid of primitive indices, ``nx * ny`` cells of ``cell_m``.
    terrain : ground parameters; lip : their Lipschitz bound.

    Returns
    -------
    rng : (S, J) float32 measured range (NaN when nothing is hit within ``max_range``).
    hit : (S, J) int32 primitive index, -1 ground, -2 no hit.
    """
    S = scan_pos.shape[0]
    J = ray_dirs.shape[0]
    out_r = np.full((S, J), np.nan, dtype=np.float32)
    out_h = np.full((S, J), NO_HIT, dtype=np.int32)
    K = center.shape[0]
    cosy = np.cos(yaw)
    siny = np.sin(yaw)
    n_cells = nx * ny
    for s in nb.prange(S):
        ox = scan_pos[s, 0]
        oy = scan_pos[s, 1]
        oz = scan_pos[s, 2]
        R = scan_rot[s]
        nxv = R[0, 0]
        nyv = R[1, 0]
        nzv = R[2, 0]
        rx = -R[0, 1]
        ry = -R[1, 1]
        # --- candidate primitives near this scan plane
        mark = np.zeros(n_cells, dtype=np.bool_)
        cells = np.empty(n_cells, dtype=np.int64)
        nc = 0
        rxy = np.sqrt(rx * rx + ry * ry) + 1e-12
        steps = int(max_range / (0.5 * cell_m)) + 2
        for q in range(steps):
            d = min(q * 0.5 * cell_m, max_range)
            fx = (ox + d * rx / rxy - grid_origin[0]) / cell_m
            fy = (oy + d * ry / rxy - grid_origin[1]) / cell_m
            ix = int(np.floor(fx))
            iy = int(np.floor(fy))
            for jx in range(ix - 1, ix + 2):
                if jx < 0 or jx >= nx:
                    continue
                for jy in range(iy - 1, iy + 2):
                    if jy < 0 or jy >= ny:
                        continue
                    ci = jx * ny + jy
                    if not mark[ci]:
                        mark[ci] = True
                        cells[nc] = ci
                        nc += 1
        cand = np.empty(K, dtype=np.int64)
        m = 0
        for a in range(nc):
            ci = cells[a]
            for p in range(cell_start[ci], cell_start[ci + 1]):
                k = cell_items[p]
                qx = bcenter[k, 0] - ox
                qy = bcenter[k, 1] - oy
                qz = bcenter[k, 2] - oz
                if abs(qx * nxv + qy * nyv + qz * nzv) > bradius[k]:
                    continue
                if qx * rx + qy * ry < -bradius[k] - 0.5:
                    continue
                cand[m] = k
                m += 1
        # --- rays
        for j in range(J):
            vx = ray_dirs[j, 0]
            vy = ray_dirs[j, 1]
            vz = ray_dirs[j, 2]
            dx = R[0, 0] * vx + R[0, 1] * vy + R[0, 2] * vz
            dy = R[1, 0] * vx + R[1, 1] * vy + R[1, 2] * vz
            dz = R[2, 0] * vx + R[2, 1] * vy + R[2, 2] * vz
            tbest = _ray_ground(terrain, lip, ox, oy, oz, dx, dy, dz, max_range)
            hit = GROUND_HIT if tbest <= max_range else NO_HIT
            for a in range(m):
                k = cand[a]
                if kind[k] == 0:
                    t0, t1 = _ray_ellipsoid(
                        center[k, 0],
                        center[k, 1],
                        center[k, 2],
                        axes[k, 0],
                        axes[k, 1],
                        axes[k, 2],
                        cosy[k],
                        siny[k],
                        ox,
                        oy,
                        oz,
                        dx,
                        dy,
                        dz,
                    )
                    for c in range(clip.shape[1]):
                        nd = clip[k, c, 0] * dx + clip[k, c, 1] * dy + clip[k, c, 2] * dz
                        slack = clip[k, c, 3] - (
                            clip[k, c, 0] * ox + clip[k, c, 1] * oy + clip[k, c, 2] * oz
                        )
                        if nd > 1e-12:
                            t1 = min(t1, slack / nd)
                        elif nd < -1e-12:
                            t0 = max(t0, slack / nd)
                        elif slack < 0.0:
                            t1 = -np.inf
                    if t1 <= 0.0 or t0 >= tbest or t0 >= t1:
                        continue
                    if t0 < 0.0:
                        t0 = 0.0
                    u = _uniform(seed, scan_index[s], j, k)
                    t = t0 - np.log(u) / extinction[k]
                    if t < t1 and t < tbest:
                        tbest = t
                        hit = k
                else:
                    t = _ray_cylinder(
                        center[k, 0],
                        center[k, 1],
                        center[k, 2],
                        axes[k, 0],
                        axes[k, 2],
                        ox,
                        oy,
                        oz,
                        dx,
                        dy,
                        dz,
                    )
                    if t < tbest:
                        tbest = t
                        hit = k
            if hit == NO_HIT or tbest > max_range:
                continue
            if noise_sd > 0.0:
                u1 = _uniform(seed, scan_index[s], j, K + 1)
                u2 = _uniform(seed, scan_index[s], j, K + 2)
                tbest += noise_sd * np.sqrt(-2.0 * np.log(u1)) * np.cos(2.0 * np.pi * u2)
            out_r[s, j] = tbest
            out_h[s, j] = hit
    return out_r, out_h


def build_grid(
    bcenter: NDArray[np.float64], cell_m: float
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float64], int, int]:
    """CSR grid of primitives by bounding-sphere centre. Valid while radii are below ``cell_m``."""
    lo = bcenter[:, :2].min(axis=0) - cell_m
    hi = bcenter[:, :2].max(axis=0) + cell_m
    nx = int(np.ceil((hi[0] - lo[0]) / cell_m)) + 1
    ny = int(np.ceil((hi[1] - lo[1]) / cell_m)) + 1
    ix = np.floor((bcenter[:, 0] - lo[0]) / cell_m).astype(np.int64)
    iy = np.floor((bcenter[:, 1] - lo[1]) / cell_m).astype(np.int64)
    cid = ix * ny + iy
    order = np.argsort(cid, kind="stable")
    counts = np.bincount(cid, minlength=nx * ny)
    start = np.zeros(nx * ny + 1, dtype=np.int64)
    np.cumsum(counts, out=start[1:])
    return start, order.astype(np.int64), lo.astype(np.float64), nx, ny


@nb.njit(cache=True, parallel=True)
def hit_points(scan_pos, scan_rot, ray_dirs, scan_of, ray_of, ranges):
    """(n,3) hit positions ``scan_pos[s] + range * scan_rot[s] @ ray_dirs[j]`` (site frame)."""
    n = scan_of.shape[0]
    out = np.empty((n, 3), dtype=np.float64)
    for i in nb.prange(n):
        s = scan_of[i]
        j = ray_of[i]
        r = np.float64(ranges[i])
        for a in range(3):
            d = (
                scan_rot[s, a, 0] * ray_dirs[j, 0]
                + scan_rot[s, a, 1] * ray_dirs[j, 1]
                + scan_rot[s, a, 2] * ray_dirs[j, 2]
            )
            out[i, a] = scan_pos[s, a] + r * d
    return out
