"""The simulated orchard: terrain, trees (trunk + foliage clumps), weeds and clutter.

Everything here lives in the *site frame*: ``u`` along the lines (tree index increasing), ``v``
across them (line index increasing), ``z`` up, metres. The orchard frame (geo-referenced,
UTM-like) is a rotation by ``bearing_rad`` plus a large offset, see :mod:`.frames`.

The scene is a flat list of primitives the ray caster understands:

* kind 0, porous ellipsoid (canopy clump or weed): centre, semi-axes, yaw about z, extinction;
* kind 1, solid vertical cylinder (trunk or post): centre = base point, axes = (r, r, height).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from treeloc.simulate.config import OrchardConfig, Surface, TreeKind

POROUS_ELLIPSOID = 0
SOLID_CYLINDER = 1
KIND_CODES = {TreeKind.NORMAL: 0, TreeKind.SMALL: 1, TreeKind.MISSING: 2}
KIND_NAMES = {v: k.value for k, v in KIND_CODES.items()}


@dataclass(frozen=True)
class Terrain:
    """Ground height ``z = z0 + a u + b v + sum_k A_k sin(ku_k u + kv_k v + phi_k)``.

    ``params`` packs (z0, a, b, then A, ku, kv, phi per wave) for the numba kernel.
    """

    params: NDArray[np.float64]

    @property
    def lipschitz(self) -> float:
        p = self.params
        waves = p[3:].reshape(-1, 4)
        return float(
            np.hypot(p[1], p[2]) + np.sum(np.abs(waves[:, 0]) * np.hypot(waves[:, 1], waves[:, 2]))
        )

    def height(self, u: NDArray[np.float64], v: NDArray[np.float64]) -> NDArray[np.float64]:
        p = self.params
        z = p[0] + p[1] * u + p[2] * v
        for a, ku, kv, ph in p[3:].reshape(-1, 4):
            z = z + a * np.sin(ku * u + kv * v + ph)
        return z

    def gradient(self, u: NDArray[np.float64], v: NDArray[np.float64]) -> tuple[NDArray, NDArray]:
        p = self.params
        gu = np.full(np.shape(u), p[1])
        gv = np.full(np.shape(u), p[2])
        for a, ku, kv, ph in p[3:].reshape(-1, 4):
            c = a * np.cos(ku * u + kv * v + ph)
            gu = gu + c * ku
            gv = gv + c * kv
        return gu, gv


@dataclass(frozen=True)
class Primitives:
    """Flat arrays of scene primitives (K of them), site frame.

    center (K,3), axes (K,3), yaw (K,), kind (K,) int8, extinction (K,) per metre (0 = solid),
    tree (K,) int32 tree id or -1, surface (K,) uint8 (:class:`Surface`).
    """

    center: NDArray[np.float64]
    axes: NDArray[np.float64]
    yaw: NDArray[np.float64]
    kind: NDArray[np.int8]
    extinction: NDArray[np.float64]
    tree: NDArray[np.int32]
    surface: NDArray[np.uint8]

    def __len__(self) -> int:
        return int(self.kind.shape[0])

    @staticmethod
    def concat(parts: list[Primitives]) -> Primitives:
        return Primitives(
            *(
                np.concatenate([getattr(p, f) for p in parts])
                for f in Primitives.__dataclass_fields__
            )
        )

    def select(self, mask: NDArray[np.bool_]) -> Primitives:
        return Primitives(*(getattr(self, f)[mask] for f in Primitives.__dataclass_fields__))

    def bounding_spheres(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Centres (K,3) and radii (K,) of spheres enclosing every primitive."""
        c = self.center.copy()
        r = np.max(self.axes, axis=1).copy()
        cyl = self.kind == SOLID_CYLINDER
        c[cyl, 2] += 0.5 * self.axes[cyl, 2]
        r[cyl] = np.hypot(self.axes[cyl, 0], 0.5 * self.axes[cyl, 2])
        return c, r


@dataclass(frozen=True)
class Trees:
    """One row per tree position (N), site frame. ``tree_id`` is stable for an orchard seed."""

    tree_id: NDArray[np.int32]
    line: NDArray[np.int32]
    index: NDArray[np.int32]
    u: NDArray[np.float64]
    v: NDArray[np.float64]
    ground_z: NDArray[np.float64]
    kind: NDArray[np.int8]
    height: NDArray[np.float64]
    width: NDArray[np.float64]
    depth: NDArray[np.float64]
    trunk_radius: NDArray[np.float64]

    def __len__(self) -> int:
        return int(self.tree_id.shape[0])


@dataclass(frozen=True)
class Orchard:
    """A whole orchard block: its trees, terrain and scene primitives (site frame)."""

    config: OrchardConfig
    trees: Trees
    terrain: Terrain
    primitives: Primitives
    line_v: NDArray[np.float64]
    u_range: tuple[float, float]
    bearing_rad: float
    geo_offset: NDArray[np.float64]
    models: tuple = ()
    clutter: Primitives | None = None


def _terrain(rng: np.random.Generator, cfg: OrchardConfig) -> Terrain:
    slope = rng.uniform(*cfg.slope)
    direction = rng.uniform(0, 2 * np.pi)
    waves = []
    for _ in range(3):
        amp = rng.uniform(*cfg.undulation_amplitude_m) / 2.0
        wavelength = rng.uniform(25.0, 90.0)
        ang = rng.uniform(0, 2 * np.pi)
        k = 2 * np.pi / wavelength
        waves.append((amp, k * np.cos(ang), k * np.sin(ang), rng.uniform(0, 2 * np.pi)))
    head = [0.0, slope * np.cos(direction), slope * np.sin(direction)]
    return Terrain(np.array(head + [x for w in waves for x in w], dtype=np.float64))


def _tree_clumps(
    rng: np.random.Generator, cfg: OrchardConfig, small: bool, width_mean_m: float
) -> tuple[NDArray, NDArray, NDArray, NDArray, float, float, float, float]:
    """Clumps of one tree relative to its trunk base: offsets (C,3), axes (C,3), yaw, extinction.

    The clump cloud is scaled so the crown's along-row extent and top are exactly the drawn
    width and height. Returns also (width, height, depth, trunk radius).
    """
    if small:
        height = rng.uniform(1.3, 2.6)
        width = rng.uniform(0.8, 1.8)
        base = rng.uniform(0.35, 0.6)
        n = int(rng.integers(1, 4))
        trunk_r = rng.uniform(0.03, 0.05)
    else:
        height = float(np.clip(rng.normal(cfg.height_mean_m, cfg.height_sd_m), *cfg.height_m))
        width = float(np.clip(rng.normal(width_mean_m, cfg.width_sd_m), *cfg.width_m))
        base = rng.uniform(0.8, 1.3)
        n = int(rng.integers(cfg.clumps[0], cfg.clumps[1] + 1))
        trunk_r = rng.uniform(0.08, 0.15)
    depth = width * rng.uniform(*cfg.depth_over_width)
    crown_h = height - base
    # clump sizes relative to the crown, centres inside it
    ax = np.column_stack(
        [
            rng.uniform(0.22, 0.36, n) * width,
            rng.uniform(0.22, 0.36, n) * depth,
            rng.uniform(0.22, 0.4, n) * crown_h,
        ]
    )
    cen = np.column_stack(
        [
            rng.uniform(-0.5, 0.5, n) * (width - 2 * ax[:, 0]),
            rng.uniform(-0.5, 0.5, n) * (depth - 2 * ax[:, 1]),
            base + ax[:, 2] + rng.uniform(0, 1, n) * np.maximum(crown_h - 2 * ax[:, 2], 0.0),
        ]
    )
    if n >= 3:  # almond crowns are vase-shaped: one high central clump, two lateral ones
        cen[0, :2] = rng.normal(0, 0.1, 2)
        cen[0, 2] = height - ax[0, 2]
        cen[1, 0] = -0.5 * width + ax[1, 0]
        cen[2, 0] = 0.5 * width - ax[2, 0]
    yaw = rng.uniform(-0.4, 0.4, n)
    ext = rng.uniform(*cfg.foliage_extinction_per_m, n)
    cen, ax = _fit_crown(cen, ax, yaw, width, height, base)
    return cen, ax, yaw, ext, width, height, depth, trunk_r


def crown_extent_u(cen: NDArray, ax: NDArray, yaw: NDArray) -> tuple[float, float]:
    """Exact min/max along ``u`` of z-rotated ellipsoids."""
    half = np.hypot(ax[:, 0] * np.cos(yaw), ax[:, 1] * np.sin(yaw))
    return float(np.min(cen[:, 0] - half)), float(np.max(cen[:, 0] + half))


def _fit_crown(cen, ax, yaw, width, height, base):
    cen = cen.copy()
    ax = ax.copy()
    for _ in range(6):  # the extent of a yawed clump mixes both axes: iterate to the width
        lo, hi = crown_extent_u(cen, ax, yaw)
        s = width / (hi - lo)
        mid = 0.5 * (lo + hi)
        cen[:, 0] = (cen[:, 0] - mid) * s
        ax[:, 0] *= s
    top = float(np.max(cen[:, 2] + ax[:, 2]))
    sz = (height - base) / max(top - base, 1e-6)
    cen[:, 2] = base + (cen[:, 2] - base) * sz
    ax[:, 2] *= sz
    return cen, ax


def _weeds(
    rng: np.random.Generator, cfg: OrchardConfig, terrain: Terrain, u_rng, v_rng
) -> Primitives:
    area = (u_rng[1] - u_rng[0]) * (v_rng[1] - v_rng[0])
    n = int(rng.poisson(cfg.weeds_per_m2 * area))
    u = rng.uniform(*u_rng, n)
    v = rng.uniform(*v_rng, n)
    axes = np.column_stack(
        [rng.uniform(0.15, 0.6, n), rng.uniform(0.15, 0.6, n), rng.uniform(0.08, 0.3, n)]
    )
    center = np.column_stack([u, v, terrain.height(u, v) + 0.3 * axes[:, 2]])
    return Primitives(
        center,
        axes,
        rng.uniform(0, np.pi, n),
        np.zeros(n, np.int8),
        rng.uniform(3.0, 8.0, n),
        np.full(n, -1, np.int32),
        np.full(n, Surface.WEED.value, np.uint8),
    )


def _clutter(rng: np.random.Generator, terrain: Terrain, line_v, u_rng) -> Primitives:
    """Line-end posts and a few bins/tanks in the headlands (surface 'clutter')."""
    cu, cv, r, h = [], [], [], []
    for v in line_v:
        for u in (u_rng[0] + 2.0, u_rng[1] - 2.0):
            cu.append(u + rng.normal(0, 0.2))
            cv.append(v + rng.normal(0, 0.1))
            r.append(rng.uniform(0.05, 0.09))
            h.append(rng.uniform(1.4, 2.2))
    for _ in range(int(rng.integers(2, 6))):
        cu.append(rng.choice([u_rng[0] - 4.0, u_rng[1] + 4.0]) + rng.normal(0, 1.5))
        cv.append(rng.uniform(line_v[0] - 5, line_v[-1] + 5))
        r.append(rng.uniform(0.3, 0.8))
        h.append(rng.uniform(0.8, 1.8))
    cu, cv, r, h = map(np.asarray, (cu, cv, r, h))
    n = cu.shape[0]
    center = np.column_stack([cu, cv, terrain.height(cu, cv) - 0.2])
    return Primitives(
        center,
        np.column_stack([r, r, h + 0.2]),
        np.zeros(n),
        np.full(n, SOLID_CYLINDER, np.int8),
        np.zeros(n),
        np.full(n, -1, np.int32),
        np.full(n, Surface.CLUTTER.value, np.uint8),
    )


@dataclass(frozen=True)
class _TreeModel:
    cen: NDArray
    ax: NDArray
    yaw: NDArray
    ext: NDArray
    trunk_r: float
    trunk_h: float


def build_orchard(orchard_seed: int, cfg: OrchardConfig, guarantee_kinds: bool = False) -> Orchard:
    """Draw an orchard from ``orchard_seed``: stable trees and ids for all its surveys.

    ``guarantee_kinds`` makes sure at least one missing and one small tree sit in each of the
    inner lines (used by ``--small`` so tests always see a gap and a replant).
    """
    rng = np.random.default_rng([orchard_seed, 0x0C4A])
    line_spacing = rng.uniform(*cfg.line_spacing_m)
    tree_spacing = rng.uniform(*cfg.tree_spacing_m)
    line_v = np.arange(cfg.n_lines) * line_spacing + rng.normal(0, 0.1, cfg.n_lines)
    line_v -= line_v[0]
    terrain = _terrain(rng, cfg)
    n = cfg.n_lines * cfg.n_positions
    line = np.repeat(np.arange(cfg.n_lines), cfg.n_positions).astype(np.int32)
    index = np.tile(np.arange(cfg.n_positions), cfg.n_lines).astype(np.int32)
    start = rng.normal(0, 0.6, cfg.n_lines)
    u = index * tree_spacing + start[line] + rng.normal(0, cfg.along_jitter_m, n)
    v = line_v[line] + rng.normal(0, cfg.across_jitter_m, n)
    draw = rng.uniform(size=n)
    kind = np.where(
        draw < cfg.missing_fraction,
        2,
        np.where(draw < cfg.missing_fraction + cfg.small_fraction, 1, 0),
    )
    if guarantee_kinds:
        for ln in range(1, cfg.n_lines - 1):
            sel = np.flatnonzero(line == ln)
            inner = sel[2:-2]
            gap = (len(inner) // 2 + 3 * (ln - 1)) % len(inner)
            if not np.any(kind[sel] == 2):
                kind[inner[gap]] = 2
            if not np.any(kind[sel] == 1):
                kind[inner[(gap + 2) % len(inner)]] = 1
    kind = kind.astype(np.int8)
    models: list[_TreeModel | None] = []
    for i in range(n):
        if kind[i] == 2:
            models.append(None)
            continue
        cen, ax, yaw, ext, _w, _h, _d, tr = _tree_clumps(
            rng, cfg, small=bool(kind[i] == 1), width_mean_m=cfg.width_over_spacing * tree_spacing
        )
        models.append(_TreeModel(cen, ax, yaw, ext, tr, float(np.min(cen[:, 2])) + 0.2))
    u_rng = (float(u.min()) - 6.0, float(u.max()) + 6.0)
    v_rng = (float(line_v[0]) - 4.0, float(line_v[-1]) + 4.0)
    weeds = _weeds(rng, cfg, terrain, u_rng, v_rng)
    clutter = _clutter(rng, terrain, line_v, u_rng)
    bearing = np.deg2rad(rng.uniform(*cfg.bearing_deg))
    geo = np.array(
        [6.0e5 + rng.uniform(-8e4, 8e4), 6.0e6 + rng.uniform(-8e4, 8e4), rng.uniform(20, 120)]
    )
    tree_id = np.arange(n, dtype=np.int32)
    gz = terrain.height(u, v)
    trees = Trees(tree_id, line, index, u, v, gz, kind, *(np.zeros(n) for _ in range(4)))
    orch = Orchard(cfg, trees, terrain, clutter, line_v, u_rng, float(bearing), geo, (), clutter)
    return _assemble(orch, models, weeds, clutter)


def _assemble(
    orch: Orchard, models: list[_TreeModel | None] | tuple, weeds: Primitives, clutter: Primitives
) -> Orchard:
    t = orch.trees
    parts = []
    height = np.zeros(len(t))
    width = np.zeros(len(t))
    depth = np.zeros(len(t))
    trunk_r = np.zeros(len(t))
    for i, m in enumerate(models):
        if m is None:
            continue
        base = np.array([t.u[i], t.v[i], t.ground_z[i]])
        c = len(m.yaw)
        parts.append(
            Primitives(
                m.cen + base,
                m.ax.copy(),
                m.yaw.copy(),
                np.zeros(c, np.int8),
                m.ext.copy(),
                np.full(c, t.tree_id[i], np.int32),
                np.full(c, Surface.CANOPY.value, np.uint8),
            )
        )
        parts.append(
            Primitives(
                (base - [0, 0, 0.2])[None, :],
                np.array([[m.trunk_r, m.trunk_r, m.trunk_h + 0.2]]),
                np.zeros(1),
                np.full(1, SOLID_CYLINDER, np.int8),
                np.zeros(1),
                np.full(1, t.tree_id[i], np.int32),
                np.full(1, Surface.TRUNK.value, np.uint8),
            )
        )
        lo, hi = crown_extent_u(m.cen, m.ax, m.yaw)
        width[i] = hi - lo
        height[i] = float(np.max(m.cen[:, 2] + m.ax[:, 2]))
        dh = np.hypot(m.ax[:, 0] * np.sin(m.yaw), m.ax[:, 1] * np.cos(m.yaw))
        depth[i] = float(np.max(m.cen[:, 1] + dh) - np.min(m.cen[:, 1] - dh))
        trunk_r[i] = m.trunk_r
    trees = replace(t, height=height, width=width, depth=depth, trunk_radius=trunk_r)
    prims = Primitives.concat(parts + [weeds, clutter])
    return replace(orch, trees=trees, primitives=prims, models=tuple(models), clutter=clutter)


def day_changes(orch: Orchard, rng: np.random.Generator) -> Orchard:
    """The same orchard seen on another day: growth, pruning, clump jitter, regrown weeds.

    Trunks stay where they are; each crown grows a little (~2 %), its clumps move a few
    centimetres and change size a little, and about one tree in six has a clump pruned back.
    """
    models = orch.models
    t = orch.trees
    new: list[_TreeModel | None] = []
    for m in models:
        if m is None:
            new.append(None)
            continue
        g = rng.normal(1.02, 0.01)
        c = len(m.yaw)
        cen = m.cen.copy()
        cen[:, :2] *= g
        cen[:, 2] = m.cen[:, 2] * g
        cen += rng.normal(0, 0.04, (c, 3))
        ax = m.ax * g * rng.normal(1.0, 0.03, (c, 3))
        if rng.uniform() < 0.17:
            k = int(rng.integers(c))
            ax[k] *= rng.uniform(0.6, 0.85)
        yaw = m.yaw + rng.normal(0, 0.03, c)
        new.append(_TreeModel(cen, ax, yaw, m.ext.copy(), m.trunk_r, m.trunk_h))
    u_rng = orch.u_range
    v_rng = (float(orch.line_v[0]) - 4.0, float(orch.line_v[-1]) + 4.0)
    weeds = _weeds(rng, orch.config, orch.terrain, u_rng, v_rng)
    zero = replace(t, height=np.zeros(len(t)))
    base = replace(orch, trees=zero)
    assert orch.clutter is not None
    return _assemble(base, new, weeds, orch.clutter)
