"""The simulated orchard: terrain, trees (trunk, scaffold leaders, foliage), weeds and clutter.

Trees are laid out in the *row frame*: ``u`` along the lines (tree index increasing), ``v``
across them (line index increasing). The *site frame* (``x, y``, ``z`` up, metres) is the
physical one the ray caster works in: the row frame bent by :class:`~.frames.Bend` (the
identity for straight lines). The orchard frame (geo-referenced, UTM-like) is a rotation of
the site frame by ``bearing_rad`` plus a large offset, see :mod:`.frames`.

A tree is built in its own frame (``x`` along its line, ``y`` across, ``z`` up, origin at the
trunk's foot) by :func:`normal_tree` or :func:`small_tree`, then placed at its trunk and turned
with its line (:func:`_assemble`).

The scene is a flat list of primitives the ray caster understands:

* kind 0, porous ellipsoid (canopy clump or weed): centre, semi-axes, yaw about z, extinction,
  and up to four clipping half-spaces ``n . p <= d`` (pruning cuts);
* kind 1, solid vertical cylinder (trunk segment, branch, post): centre = base point,
  axes = (r, r, height).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from treeloc.simulate.config import OrchardConfig, Surface, TreeKind, TreeModelName
from treeloc.simulate.frames import Bend

POROUS_ELLIPSOID = 0
SOLID_CYLINDER = 1
KIND_CODES = {TreeKind.NORMAL: 0, TreeKind.SMALL: 1, TreeKind.MISSING: 2}
KIND_NAMES = {v: k.value for k, v in KIND_CODES.items()}
#: clipping half-spaces per primitive; an unused slot is ``(0, 0, 0, 1)`` (0 <= 1: everywhere)
N_CLIP = 4
NO_CLIP = np.array([0.0, 0.0, 0.0, 1.0])


@dataclass(frozen=True)
class Terrain:
    """Ground height ``z = z0 + a x + b y + sum_k A_k sin(kx_k x + ky_k y + phi_k)`` (site frame).

    ``params`` packs (z0, a, b, then A, kx, ky, phi per wave) for the numba kernel.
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
    tree (K,) int32 tree id or -1, surface (K,) uint8 (:class:`Surface`), clip (K, N_CLIP, 4)
    half-spaces ``clip[k, j, :3] . p <= clip[k, j, 3]`` that ellipsoid ``k`` is cut to.
    """

    center: NDArray[np.float64]
    axes: NDArray[np.float64]
    yaw: NDArray[np.float64]
    kind: NDArray[np.int8]
    extinction: NDArray[np.float64]
    tree: NDArray[np.int32]
    surface: NDArray[np.uint8]
    clip: NDArray[np.float64]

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


def no_clip(n: int) -> NDArray[np.float64]:
    """(n, N_CLIP, 4) clipping planes that cut nothing."""
    return np.broadcast_to(NO_CLIP, (n, N_CLIP, 4)).copy()


def _solid(center, radius, height, tree, surface) -> Primitives:
    n = len(radius)
    return Primitives(
        np.asarray(center, dtype=np.float64).reshape(n, 3),
        np.column_stack([radius, radius, height]).astype(np.float64),
        np.zeros(n),
        np.full(n, SOLID_CYLINDER, np.int8),
        np.zeros(n),
        np.broadcast_to(np.asarray(tree, np.int32), (n,)).copy(),
        np.broadcast_to(np.asarray(surface, np.uint8), (n,)).copy(),
        no_clip(n),
    )


@dataclass(frozen=True)
class Trees:
    """One row per tree position (N). ``tree_id`` is stable for an orchard seed.

    ``u, v`` row frame; ``x, y`` site frame; ``ground_z`` at the trunk. ``height`` is the crown
    top above the trunk's foot, ``width`` / ``depth`` the crown's extent along / across its
    line, ``crown_lo`` / ``crown_hi`` that along-line extent relative to the trunk (a leaning
    or lopsided crown is off centre), all in metres; zero for a missing tree.
    """

    tree_id: NDArray[np.int32]
    line: NDArray[np.int32]
    index: NDArray[np.int32]
    u: NDArray[np.float64]
    v: NDArray[np.float64]
    x: NDArray[np.float64]
    y: NDArray[np.float64]
    ground_z: NDArray[np.float64]
    kind: NDArray[np.int8]
    height: NDArray[np.float64]
    width: NDArray[np.float64]
    depth: NDArray[np.float64]
    trunk_radius: NDArray[np.float64]
    crown_lo: NDArray[np.float64]
    crown_hi: NDArray[np.float64]

    def __len__(self) -> int:
        return int(self.tree_id.shape[0])


@dataclass(frozen=True)
class TreeModel:
    """One tree in its own frame (x along its line, y across, z up, origin at the trunk's foot).

    Foliage clumps: ``cen`` (C,3), ``ax`` (C,3) semi-axes, ``yaw`` (C,), ``ext`` (C,) extinction
    per metre, ``clip`` (C, N_CLIP, 4) pruning cuts. Wood (vertical cylinders, the first ones
    the trunk): ``wood_base`` (B,3) foot points, ``wood_r`` (B,), ``wood_h`` (B,),
    ``wood_surface`` (B,) :class:`Surface` codes. ``trunk_r`` is the trunk's radius.
    """

    cen: NDArray
    ax: NDArray
    yaw: NDArray
    ext: NDArray
    clip: NDArray
    wood_base: NDArray
    wood_r: NDArray
    wood_h: NDArray
    wood_surface: NDArray
    trunk_r: float

    def crown_extent(self) -> tuple[float, float, float, float, float]:
        """(lo, hi) along x, (lo, hi) along y and top z of the clipped crown."""
        lo_x, hi_x = crown_extent_u(self.cen, self.ax, self.yaw)
        hy = np.hypot(self.ax[:, 0] * np.sin(self.yaw), self.ax[:, 1] * np.cos(self.yaw))
        lo_y, hi_y = float(np.min(self.cen[:, 1] - hy)), float(np.max(self.cen[:, 1] + hy))
        top = self.cen[:, 2] + self.ax[:, 2]
        # axis-aligned cuts (the only ones trees get) bound the extents exactly enough
        n = self.clip[:, :, :3]
        d = self.clip[:, :, 3]
        for axis in range(3):
            pos = (n[:, :, axis] > 0.5) & (np.abs(n).sum(axis=2) < 1.0 + 1e-9)
            neg = (n[:, :, axis] < -0.5) & (np.abs(n).sum(axis=2) < 1.0 + 1e-9)
            if axis == 2 and pos.any():
                cut = np.where(pos, d, np.inf).min(axis=1)
                top = np.minimum(top, cut)
            if axis == 0 and pos.any():
                hi_x = min(hi_x, float(np.where(pos, d, np.inf).min()))
            if axis == 0 and neg.any():
                lo_x = max(lo_x, -float(np.where(neg, d, np.inf).min()))
            if axis == 1 and pos.any():
                hi_y = min(hi_y, float(np.where(pos, d, np.inf).min()))
            if axis == 1 and neg.any():
                lo_y = max(lo_y, -float(np.where(neg, d, np.inf).min()))
        return lo_x, hi_x, lo_y, hi_y, float(np.max(top))

    def scaled(
        self, g: float, rng: np.random.Generator, jitter_m: float, size_sd: float
    ) -> TreeModel:
        """The same tree grown by ``g`` about its foot, clumps jittered (another day)."""
        c = len(self.yaw)
        cen = self.cen * g + rng.normal(0, jitter_m, (c, 3))
        ax = self.ax * g * rng.normal(1.0, size_sd, (c, 3))
        clip = self.clip.copy()
        clip[:, :, 3] = np.where(np.all(clip[:, :, :3] == 0, axis=2), 1.0, clip[:, :, 3] * g)
        yaw = self.yaw + rng.normal(0, 0.03, c)
        return replace(self, cen=cen, ax=ax, yaw=yaw, clip=clip)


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
    bend: Bend = Bend()
    extra: Primitives | None = None


def _terrain(rng: np.random.Generator, cfg: OrchardConfig) -> Terrain:
    slope = rng.uniform(*cfg.slope)
    direction = rng.uniform(0, 2 * np.pi)
    waves = []
    for _ in range(3):
        amp = rng.uniform(*cfg.undulation_amplitude_m) / 2.0
        wavelength = rng.uniform(*cfg.undulation_wavelength_m)
        ang = rng.uniform(0, 2 * np.pi)
        k = 2 * np.pi / wavelength
        waves.append((amp, k * np.cos(ang), k * np.sin(ang), rng.uniform(0, 2 * np.pi)))
    head = [0.0, slope * np.cos(direction), slope * np.sin(direction)]
    return Terrain(np.array(head + [x for w in waves for x in w], dtype=np.float64))


def crown_extent_u(cen: NDArray, ax: NDArray, yaw: NDArray) -> tuple[float, float]:
    """Exact min/max along ``u`` of z-rotated ellipsoids."""
    half = np.hypot(ax[:, 0] * np.cos(yaw), ax[:, 1] * np.sin(yaw))
    return float(np.min(cen[:, 0] - half)), float(np.max(cen[:, 0] + half))


def _fit_crown(cen, ax, yaw, width, depth, height, base):
    """Scale clump offsets so the crown is ``width`` long, ``depth`` deep and ``height`` tall.

    Along x and y the crown is centred on the trunk (lean is added afterwards); z is scaled
    about ``base`` so that the highest clump top is at ``height``. ``depth`` None: y is kept.
    """
    cen = cen.copy()
    ax = ax.copy()
    for _ in range(6):  # the extent of a yawed clump mixes both axes: iterate to the width
        lo, hi = crown_extent_u(cen, ax, yaw)
        s = width / (hi - lo)
        mid = 0.5 * (lo + hi)
        cen[:, 0] = (cen[:, 0] - mid) * s
        ax[:, 0] *= s
        if depth is None:
            continue
        hy = np.hypot(ax[:, 0] * np.sin(yaw), ax[:, 1] * np.cos(yaw))
        lo_y, hi_y = np.min(cen[:, 1] - hy), np.max(cen[:, 1] + hy)
        sy = depth / (hi_y - lo_y)
        cen[:, 1] = (cen[:, 1] - 0.5 * (lo_y + hi_y)) * sy
        ax[:, 1] *= sy
    top = float(np.max(cen[:, 2] + ax[:, 2]))
    sz = (height - base) / max(top - base, 1e-6)
    cen[:, 2] = base + (cen[:, 2] - base) * sz
    ax[:, 2] *= sz
    return cen, ax


def _lean_offset(z: NDArray, fork: float, lean_xy: NDArray, trunk_fraction: float) -> NDArray:
    """(n,2) horizontal displacement at heights ``z`` of a tree leaning by ``lean_xy`` (tan of
    the crown's lean along x, y): the trunk leans by ``trunk_fraction`` of it up to the fork,
    the leaders by the full lean above."""
    z = np.asarray(z, dtype=np.float64)
    below = np.minimum(np.maximum(z, 0.0), fork) * trunk_fraction
    above = np.maximum(z - fork, 0.0)
    return (below + above)[:, None] * lean_xy[None, :]


def _lean(rng: np.random.Generator, cfg: OrchardConfig) -> NDArray:
    if rng.uniform() < cfg.strong_lean_fraction:
        angle = np.deg2rad(rng.uniform(*cfg.strong_lean_deg))
    else:
        angle = abs(np.deg2rad(rng.normal(0.0, cfg.lean_sd_deg)))
    az = rng.uniform(0, 2 * np.pi)
    return np.tan(angle) * np.array([np.cos(az), np.sin(az)])


def normal_tree(
    rng: np.random.Generator,
    cfg: OrchardConfig,
    height: float,
    width: float,
    hedge: float | None = None,
    tilt_deg: tuple[float, float] | None = None,
) -> TreeModel:
    """A grown tree of crown ``height`` and along-row ``width`` (m), in its own frame.

    The trunk forks at ``fork_height_m`` into 2-5 scaffold leaders (open vase), each tilted
    outwards at its own azimuth and ending in a sub-crown of foliage clumps; a leader may fork
    again into two tips. The tips' heights differ, so the crown's top edge seen from the alley
    has several bumps, at places and heights of its own. The crown is fitted to ``width`` and
    ``height``, then made individual: a dead leader's sub-crown removed (a gap), clumps
    dropped, the whole tree leaned (the trunk less than the crown), a topping cut, a side cut,
    the hedge faces of its line (``hedge``: half depth of the cut, m; None = not hedged), and
    low branches near the trunk. Leaf density varies from tree to tree. ``tilt_deg`` (the
    leaders' tilt from vertical, degrees) is the cultivar's habit; default the config's.
    """
    depth = width * rng.uniform(*cfg.depth_over_width)
    fork = rng.uniform(*cfg.fork_height_m)
    crown_h = height - fork
    n_lead = int(rng.integers(cfg.leaders[0], cfg.leaders[1] + 1))
    az = rng.uniform(0, 2 * np.pi) + 2 * np.pi * np.arange(n_lead) / n_lead
    az += rng.normal(0.0, 0.35, n_lead)
    tilt = np.deg2rad(rng.uniform(*(tilt_deg or cfg.leader_tilt_deg), n_lead))
    length = rng.uniform(*cfg.leader_length, n_lead)
    tips: list[tuple[float, float, float, int]] = []
    for i in range(n_lead):
        if rng.uniform() < cfg.forked_leader_fraction:
            spread = rng.uniform(0.25, 0.6)
            tips.append((az[i] - spread, tilt[i] * rng.uniform(0.8, 1.2), length[i], i))
            tips.append(
                (
                    az[i] + spread,
                    tilt[i] * rng.uniform(0.8, 1.2),
                    length[i] * rng.uniform(0.8, 1.0),
                    i,
                )
            )
        else:
            tips.append((az[i], tilt[i], length[i], i))
    cen_l, ax_l, group = [], [], []
    for j, (a, t, r, _i) in enumerate(tips):
        # a leader of relative length r tilted by t: its sub-crown sits at its tip
        rs_h = rng.uniform(*cfg.subcrown_radius) * width
        rs_z = rng.uniform(*cfg.subcrown_height) * crown_h
        zc = fork + max(crown_h * r * np.cos(t) - rs_z, 0.3)
        reach = crown_h * r * np.sin(t)
        c = np.array([reach * np.cos(a), reach * np.sin(a), zc])
        m = int(rng.integers(cfg.clumps_per_leader[0], cfg.clumps_per_leader[1] + 1))
        d = rng.normal(size=(m, 3))
        d[:, 2] = np.abs(d[:, 2]) * 0.8 - 0.3  # leaves sit mostly on top and outside
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        size = np.array([rs_h, rs_h, rs_z])
        cen_l.append(c + d * rng.uniform(0.3, 0.7, (m, 1)) * size)
        ax_l.append(rng.uniform(0.45, 0.75, (m, 3)) * size)
        # inner foliage along the leader, between the fork and the sub-crown: seen from the
        # alley the other leaders' wood and leaves fill the vase, it is rarely see-through
        f = rng.uniform(0.35, 0.6)
        mid = np.array([c[0] * f, c[1] * f, fork + (zc - fork) * f])
        cen_l.append(mid[None, :])
        ax_l.append((rng.uniform(0.5, 0.8, 3) * np.array([rs_h, rs_h, 0.8 * rs_z]))[None, :])
        group.append(np.append(np.full(m, j), -1))
    # the crown's core above the fork, where the leaders' inner shoots meet
    cen_l.append(np.array([[0.0, 0.0, fork + rng.uniform(0.35, 0.5) * crown_h]]))
    ax_l.append((rng.uniform(0.22, 0.32, 3) * np.array([width, depth, crown_h]))[None, :])
    group.append(np.array([-1]))
    cen = np.concatenate(cen_l)
    ax = np.concatenate(ax_l)
    grp = np.concatenate(group)
    yaw = rng.uniform(-0.4, 0.4, len(grp))
    # gaps: a dead or broken leader's sub-crown is gone, and a few clumps are
    keep = np.ones(len(grp), bool)
    if len(tips) >= 3 and rng.uniform() < cfg.dead_limb_fraction:
        keep &= grp != int(rng.integers(len(tips)))
    keep &= (rng.uniform(size=len(grp)) >= cfg.clump_dropout) | (grp < 0)
    cen, ax, yaw, grp = cen[keep], ax[keep], yaw[keep], grp[keep]
    cen, ax = _fit_crown(cen, ax, yaw, width, depth, height, fork)
    density = float(np.exp(rng.normal(0.0, cfg.density_sd)))
    ext = rng.uniform(*cfg.foliage_extinction_per_m, len(grp)) * density
    # the ends of the crown along its line are sparser (shaded by, and trimmed off, the
    # neighbours): a crown thins towards where it meets the next one
    xn = np.abs(cen[:, 0]) / (0.5 * width)
    ext *= 1.0 - cfg.end_thinning * np.clip(2.0 * xn - 1.0, 0.0, 1.0)
    lean = _lean(rng, cfg)
    cen[:, :2] += _lean_offset(cen[:, 2], fork, lean, cfg.trunk_lean_fraction)
    clip = no_clip(len(grp))
    slot = 0
    lo, hi = crown_extent_u(cen, ax, yaw)
    if rng.uniform() < cfg.topped_fraction:
        top = float(np.max(cen[:, 2] + ax[:, 2]))
        clip[:, slot] = (0.0, 0.0, 1.0, top * rng.uniform(*cfg.topping_height))
        slot += 1
    if rng.uniform() < cfg.side_cut_fraction:
        side = 1.0 if rng.uniform() < 0.5 else -1.0
        reach = hi if side > 0 else -lo
        if reach > 0.5:
            clip[:, slot] = (side, 0.0, 0.0, reach * rng.uniform(0.75, 0.9))
            slot += 1
    if hedge is not None:
        clip[:, slot] = (0.0, 1.0, 0.0, hedge)
        clip[:, slot + 1] = (0.0, -1.0, 0.0, hedge)
    n_sprout = int(rng.poisson(cfg.sprouts_per_tree))
    if n_sprout:
        # water sprouts: thin vertical shoots standing above the crown
        tops = cen[:, 2] + ax[:, 2]
        pick = rng.choice(np.flatnonzero(tops >= np.median(tops)), n_sprout)
        top = cen[pick] + np.column_stack(
            [rng.uniform(-0.5, 0.5, (n_sprout, 2)) * ax[pick, :2], ax[pick, 2]]
        )
        sp_ax = np.column_stack(
            [
                rng.uniform(0.1, 0.2, n_sprout),
                rng.uniform(0.1, 0.2, n_sprout),
                rng.uniform(0.3, 0.7, n_sprout),
            ]
        )
        cen = np.vstack([cen, top + np.column_stack([np.zeros((n_sprout, 2)), 0.4 * sp_ax[:, 2]])])
        ax = np.vstack([ax, sp_ax])
        yaw = np.concatenate([yaw, np.zeros(n_sprout)])
        ext = np.concatenate([ext, rng.uniform(2.5, 4.0, n_sprout) * density])
        clip = np.concatenate([clip, no_clip(n_sprout)])  # they grow back through the cuts
    if rng.uniform() < cfg.low_canopy_fraction:
        k = int(rng.integers(1, 3))
        az_low = rng.uniform(0, 2 * np.pi, k)
        r_low = rng.uniform(0.2, 1.0, k)
        low = np.column_stack(
            [r_low * np.cos(az_low), r_low * np.sin(az_low), rng.uniform(0.3, 0.8, k)]
        )
        low_ax = np.column_stack(
            [rng.uniform(0.35, 0.7, k), rng.uniform(0.35, 0.7, k), rng.uniform(0.2, 0.35, k)]
        )
        cen = np.vstack([cen, low])
        ax = np.vstack([ax, low_ax])
        yaw = np.concatenate([yaw, rng.uniform(-0.4, 0.4, k)])
        ext = np.concatenate([ext, rng.uniform(1.5, 3.0, k) * density])
        clip = np.concatenate([clip, no_clip(k)])
    # wood: a trunk of three stacked segments up to the fork, two per leader above it
    trunk_r = rng.uniform(0.08, 0.15)
    z = np.array([-0.2, fork / 3, 2 * fork / 3])
    seg_h = np.array([fork / 3 + 0.2, fork / 3, fork / 3 + 0.1])
    off = _lean_offset(z + 0.5 * seg_h, fork, lean, cfg.trunk_lean_fraction)
    base = [np.column_stack([off, z])]
    radius = [np.full(3, trunk_r)]
    heights = [seg_h]
    for a, t, r, _i in tips[:: 2 if len(tips) > 5 else 1]:
        wood_len = 0.35 * crown_h * r
        zs = fork + np.array([0.0, 0.5]) * wood_len * np.cos(t)
        reach = (zs + 0.25 * wood_len * np.cos(t) - fork) * np.tan(t)
        xy = reach[:, None] * np.array([np.cos(a), np.sin(a)])[None, :]
        xy += _lean_offset(zs + 0.25 * wood_len, fork, lean, cfg.trunk_lean_fraction)
        base.append(np.column_stack([xy, zs]))
        radius.append(np.full(2, trunk_r * rng.uniform(0.4, 0.6)))
        heights.append(np.full(2, 0.5 * wood_len * np.cos(t)))
    wood_base = np.concatenate(base)
    n_wood = len(wood_base)
    surf = np.full(n_wood, Surface.BRANCH.value, np.uint8)
    surf[:3] = Surface.TRUNK.value
    return TreeModel(
        cen,
        ax,
        yaw,
        ext,
        clip,
        wood_base,
        np.concatenate(radius),
        np.concatenate(heights),
        surf,
        float(trunk_r),
    )


def small_tree(
    rng: np.random.Generator,
    cfg: OrchardConfig,
    height: tuple[float, float] = (1.3, 2.6),
    width: tuple[float, float] = (0.8, 1.8),
) -> TreeModel:
    """A young replant or a stunted tree: a thin stem and one to three clumps, a slight lean."""
    h = rng.uniform(*height)
    w = rng.uniform(*width)
    base = rng.uniform(0.35, 0.6)
    n = int(rng.integers(1, 4))
    trunk_r = rng.uniform(0.03, 0.05)
    depth = w * rng.uniform(*cfg.depth_over_width)
    cen, ax = _clump_cloud(rng, n, (w, depth, h - base), base, (0.3, 0.45), (0.3, 0.45))
    yaw = rng.uniform(-0.4, 0.4, n)
    cen, ax = _fit_crown(cen, ax, yaw, w, depth, h, base)
    lean = np.tan(abs(np.deg2rad(rng.normal(0.0, cfg.lean_sd_deg)))) * np.array([1.0, 0.0])
    lean = lean * np.sign(rng.uniform(-1, 1))
    cen[:, :2] += _lean_offset(cen[:, 2], base, lean, 1.0)
    density = float(np.exp(rng.normal(0.0, cfg.density_sd)))
    ext = rng.uniform(*cfg.foliage_extinction_per_m, n) * density
    return _on_one_trunk(cen, ax, yaw, ext, float(trunk_r))


def _clump_cloud(
    rng: np.random.Generator,
    n: int,
    size: tuple[float, float, float],
    base: float,
    semi_xy: tuple[float, float],
    semi_z: tuple[float, float],
) -> tuple[np.ndarray, np.ndarray]:
    """``n`` foliage clumps inside a crown of ``size`` (width, depth, height above ``base``):
    their semi-axes (n, 3), fractions ``semi_xy`` / ``semi_z`` of the size, and centres (n, 3)
    drawn so each clump fits the box (the draws in the simulator's historical order)."""
    w, depth, crown_h = size
    ax = np.column_stack(
        [
            rng.uniform(*semi_xy, n) * w,
            rng.uniform(*semi_xy, n) * depth,
            rng.uniform(*semi_z, n) * crown_h,
        ]
    )
    cen = np.column_stack(
        [
            rng.uniform(-0.5, 0.5, n) * (w - 2 * ax[:, 0]),
            rng.uniform(-0.5, 0.5, n) * (depth - 2 * ax[:, 1]),
            base + ax[:, 2] + rng.uniform(0, 1, n) * np.maximum(crown_h - 2 * ax[:, 2], 0.0),
        ]
    )
    return cen, ax


def simple_tree(
    rng: np.random.Generator, cfg: OrchardConfig, small: bool, width_mean_m: float
) -> TreeModel:
    """A ``simple`` tree (``OrchardConfig.tree_model``): a few foliage clumps on one trunk.

    The clump cloud is scaled so the crown's along-row extent and top are exactly the drawn
    width and height (its depth is what the clumps give); grown crowns are vase-shaped (one
    high central clump, two lateral ones). The random draws are those of the simulator before
    ``individual`` trees existed, so its orchards and the README's numbers stay as they were.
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
    cen, ax = _clump_cloud(rng, n, (width, depth, height - base), base, (0.22, 0.36), (0.22, 0.4))
    if n >= 3:
        cen[0, :2] = rng.normal(0, 0.1, 2)
        cen[0, 2] = height - ax[0, 2]
        cen[1, 0] = -0.5 * width + ax[1, 0]
        cen[2, 0] = 0.5 * width - ax[2, 0]
    yaw = rng.uniform(-0.4, 0.4, n)
    ext = rng.uniform(*cfg.foliage_extinction_per_m, n)
    cen, ax = _fit_crown(cen, ax, yaw, width, None, height, base)
    return _on_one_trunk(cen, ax, yaw, ext, float(trunk_r))


def _on_one_trunk(
    cen: np.ndarray, ax: np.ndarray, yaw: np.ndarray, ext: np.ndarray, trunk_r: float
) -> TreeModel:
    """Foliage clumps on one trunk from 0.2 m below ground to 0.4 m above the lowest clump."""
    top = (float(np.min(cen[:, 2])) + 0.2) + 0.2  # as the trees were drawn before: same bits
    return TreeModel(
        cen,
        ax,
        yaw,
        ext,
        no_clip(cen.shape[0]),
        np.array([[0.0, 0.0, -0.2]]),
        np.array([trunk_r]),
        np.array([top]),
        np.array([Surface.TRUNK.value], np.uint8),
        trunk_r,
    )


def _weeds(
    rng: np.random.Generator, cfg: OrchardConfig, terrain: Terrain, bend: Bend, u_rng, v_rng
) -> Primitives:
    area = (u_rng[1] - u_rng[0]) * (v_rng[1] - v_rng[0])
    n = int(rng.poisson(cfg.weeds_per_m2 * area))
    xy = bend.to_site(
        np.column_stack([rng.uniform(u_rng[0], u_rng[1], n), rng.uniform(v_rng[0], v_rng[1], n)])
    )
    axes = np.column_stack(
        [rng.uniform(0.15, 0.6, n), rng.uniform(0.15, 0.6, n), rng.uniform(0.08, 0.3, n)]
    )
    center = np.column_stack([xy, terrain.height(xy[:, 0], xy[:, 1]) + 0.3 * axes[:, 2]])
    return Primitives(
        center,
        axes,
        rng.uniform(0, np.pi, n),
        np.zeros(n, np.int8),
        rng.uniform(3.0, 8.0, n),
        np.full(n, -1, np.int32),
        np.full(n, Surface.WEED.value, np.uint8),
        no_clip(n),
    )


def _clutter(rng: np.random.Generator, terrain: Terrain, bend: Bend, line_v, u_rng) -> Primitives:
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
    xy = bend.to_site(np.column_stack([np.asarray(cu), np.asarray(cv)]))
    center = np.column_stack([xy, terrain.height(xy[:, 0], xy[:, 1]) - 0.2])
    return _solid(center, np.asarray(r), np.asarray(h) + 0.2, -1, Surface.CLUTTER.value)


def _vigour(rng: np.random.Generator, cfg: OrchardConfig, u: NDArray, line: NDArray) -> NDArray:
    """(n,) zero-mean, unit-variance smooth field along each line (soil, water, rootstock)."""
    out = np.zeros(len(u))
    for ln in np.unique(line):
        sel = line == ln
        for _ in range(3):
            k = 2 * np.pi / rng.uniform(*cfg.vigour_wavelength_m)
            out[sel] += np.sqrt(2.0 / 3.0) * np.sin(k * u[sel] + rng.uniform(0, 2 * np.pi))
    return out


def _simple_models(
    rng: np.random.Generator, cfg: OrchardConfig, kind: NDArray, tree_spacing: float
) -> list[TreeModel | None]:
    """``simple`` trees, one per position (None where the tree is missing)."""
    width_mean = cfg.width_over_spacing * tree_spacing
    return [
        None if k == 2 else simple_tree(rng, cfg, small=bool(k == 1), width_mean_m=width_mean)
        for k in kind
    ]


def _individual_models(
    rng: np.random.Generator,
    cfg: OrchardConfig,
    kind: NDArray,
    line: NDArray,
    index: NDArray,
    arc: NDArray,
    tree_spacing: float,
) -> list[TreeModel | None]:
    """``individual`` trees, one per position (None where the tree is missing)."""
    n = len(kind)
    vig = _vigour(rng, cfg, arc, line)
    a, b = np.sqrt(cfg.vigour_fraction), np.sqrt(1.0 - cfg.vigour_fraction)
    z_h = a * vig + b * rng.normal(size=n)
    z_w = 0.6 * a * vig + np.sqrt(1.0 - 0.36 * cfg.vigour_fraction) * rng.normal(size=n)
    # cultivars: a pollinizer (upright habit) every few trees, the main one spreading
    period = cfg.pollinizer_period
    phase = rng.integers(0, max(period, 1), cfg.n_lines)
    upright = (period > 0) & ((index + phase[line]) % max(period, 1) == 0)
    # younger trees: replanted a few years ago, between grown ones
    young = rng.uniform(size=n) < cfg.young_fraction
    age = np.where(young, rng.uniform(0.6, 0.85, n), 1.0)
    size_h = np.where(upright, 1.08, 0.97) * age
    size_w = np.where(upright, 0.88, 1.05) * np.sqrt(age)
    h_mean = cfg.height_mean_m + cfg.height_sd_m * z_h
    heights = np.clip(
        h_mean * size_h, min(cfg.height_m[0], 0.6 * cfg.height_mean_m), cfg.height_m[1]
    )
    w_mean = cfg.width_over_spacing * tree_spacing + cfg.width_sd_m * z_w
    widths = np.clip(w_mean * size_w, 0.6 * cfg.width_m[0], cfg.width_m[1])
    hedged = rng.uniform(size=cfg.n_lines) < cfg.hedged_line_fraction
    # a hedged line is cut to one half depth (m) on both faces: the wider crowns lose most
    mean_half_depth = 0.25 * float(np.mean(widths)) * float(np.sum(cfg.depth_over_width))
    hedge_m = mean_half_depth * rng.uniform(*cfg.hedge_depth, cfg.n_lines)
    models: list[TreeModel | None] = []
    for i in range(n):
        if kind[i] == 2:
            models.append(None)
        elif kind[i] == 1:
            models.append(small_tree(rng, cfg))
        else:
            hedge = float(hedge_m[line[i]]) if hedged[line[i]] else None
            habit = cfg.upright_tilt_deg if upright[i] else cfg.leader_tilt_deg
            models.append(normal_tree(rng, cfg, float(heights[i]), float(widths[i]), hedge, habit))
    return models


def build_orchard(orchard_seed: int, cfg: OrchardConfig, guarantee_kinds: bool = False) -> Orchard:
    """Draw an orchard from ``orchard_seed``: stable trees and ids for all its surveys.

    ``guarantee_kinds`` makes sure at least one missing and one small tree sit in each of the
    inner lines (used by ``--small`` so tests always see a gap and a replant). With
    ``individual`` trees the line every later-day survey scans (:func:`changes_line`) keeps
    ``cfg.replant_gaps`` gaps at inner positions, where :func:`draw_changes` plants.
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
    arc = index * tree_spacing + start[line] + rng.normal(0, cfg.along_jitter_m, n)
    v = line_v[line] + rng.normal(0, cfg.across_jitter_m, n)
    bend = Bend(0.0 if cfg.curve_radius_m is None else 1.0 / cfg.curve_radius_m)
    u = bend.u_of_arc(arc, line_v[line])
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
    if cfg.tree_model is TreeModelName.SIMPLE:
        models = _simple_models(rng, cfg, kind, tree_spacing)
    else:
        _reserve_gaps(kind, line, index, changes_line(cfg.n_lines), cfg.replant_gaps, orchard_seed)
        models = _individual_models(rng, cfg, kind, line, index, arc, tree_spacing)
    u_rng = (float(u.min()) - 6.0, float(u.max()) + 6.0)
    v_rng = (float(line_v[0]) - 4.0, float(line_v[-1]) + 4.0)
    weeds = _weeds(rng, cfg, terrain, bend, u_rng, v_rng)
    clutter = _clutter(rng, terrain, bend, line_v, u_rng)
    bearing = np.deg2rad(rng.uniform(*cfg.bearing_deg))
    geo = np.array(
        [6.0e5 + rng.uniform(-8e4, 8e4), 6.0e6 + rng.uniform(-8e4, 8e4), rng.uniform(20, 120)]
    )
    tree_id = np.arange(n, dtype=np.int32)
    xy = bend.to_site(np.column_stack([u, v]))
    gz = terrain.height(xy[:, 0], xy[:, 1])
    zeros = [np.zeros(n) for _ in range(6)]
    trees = Trees(
        tree_id,
        line,
        index,
        u,
        v,
        xy[:, 0],
        xy[:, 1],
        gz,
        kind,
        zeros[0],
        zeros[1],
        zeros[2],
        zeros[3],
        zeros[4],
        zeros[5],
    )
    orch = Orchard(
        cfg, trees, terrain, clutter, line_v, u_rng, float(bearing), geo, (), clutter, bend
    )
    return _assemble(orch, models, weeds, clutter)


def _assemble(
    orch: Orchard,
    models: list[TreeModel | None] | tuple,
    weeds: Primitives,
    clutter: Primitives,
    extra: Primitives | None = None,
) -> Orchard:
    """Place every tree model at its trunk, turned with its line; truth sizes from the models."""
    t = orch.trees
    parts = []
    size = {k: np.zeros(len(t)) for k in ("height", "width", "depth", "trunk_r", "lo", "hi")}
    heading = orch.bend.heading(t.u)
    for i, m in enumerate(models):
        if m is None:
            continue
        c, s = np.cos(heading[i]), np.sin(heading[i])
        rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        base = np.array([t.x[i], t.y[i], t.ground_z[i]])
        clip = m.clip.copy()
        normal = clip[:, :, :3] @ rot.T
        clip[:, :, :3] = normal
        clip[:, :, 3] = clip[:, :, 3] + normal @ base
        k = len(m.yaw)
        parts.append(
            Primitives(
                m.cen @ rot.T + base,
                m.ax.copy(),
                m.yaw + heading[i],
                np.zeros(k, np.int8),
                m.ext.copy(),
                np.full(k, t.tree_id[i], np.int32),
                np.full(k, Surface.CANOPY.value, np.uint8),
                clip,
            )
        )
        parts.append(
            _solid(m.wood_base @ rot.T + base, m.wood_r, m.wood_h, t.tree_id[i], m.wood_surface)
        )
        lo, hi, lo_y, hi_y, top = m.crown_extent()
        size["height"][i] = top
        size["width"][i] = hi - lo
        size["depth"][i] = hi_y - lo_y
        size["trunk_r"][i] = m.trunk_r
        size["lo"][i] = lo
        size["hi"][i] = hi
    trees = replace(
        t,
        height=size["height"],
        width=size["width"],
        depth=size["depth"],
        trunk_radius=size["trunk_r"],
        crown_lo=size["lo"],
        crown_hi=size["hi"],
    )
    prims = Primitives.concat(parts + [weeds, clutter] + ([extra] if extra is not None else []))
    return replace(
        orch, trees=trees, primitives=prims, models=tuple(models), clutter=clutter, extra=extra
    )


def _simple_day(m: TreeModel, g: float, rng: np.random.Generator) -> TreeModel:
    """:func:`day_changes` of a ``simple`` tree, with the draws in the order they always were."""
    c = len(m.yaw)
    cen = m.cen * g + rng.normal(0, 0.04, (c, 3))
    ax = m.ax * g * rng.normal(1.0, 0.03, (c, 3))
    if rng.uniform() < 0.17:
        k = int(rng.integers(c))
        ax[k] *= rng.uniform(0.6, 0.85)
    yaw = m.yaw + rng.normal(0, 0.03, c)
    return replace(m, cen=cen, ax=ax, yaw=yaw)


def day_changes(orch: Orchard, rng: np.random.Generator) -> Orchard:
    """The same orchard seen on another day: growth, pruning, clump jitter, regrown weeds.

    Trunks stay where they are; each crown grows a little (~2 %), its clumps move a few
    centimetres and change size a little, and about one tree in six has a clump pruned back.
    """
    new: list[TreeModel | None] = []
    for m in orch.models:
        if m is None:
            new.append(None)
            continue
        g = rng.normal(1.02, 0.01)
        if orch.config.tree_model is TreeModelName.SIMPLE:
            new.append(_simple_day(m, g, rng))
            continue
        grown = m.scaled(g, rng, 0.04, 0.03)
        if rng.uniform() < 0.17:
            ax = grown.ax.copy()
            k = int(rng.integers(len(ax)))
            ax[k] *= rng.uniform(0.6, 0.85)
            grown = replace(grown, ax=ax)
        # the wood does not grow in a season: keep the trunk where it is
        new.append(replace(grown, wood_base=m.wood_base, wood_r=m.wood_r, wood_h=m.wood_h))
    u_rng = orch.u_range
    v_rng = (float(orch.line_v[0]) - 4.0, float(orch.line_v[-1]) + 4.0)
    weeds = _weeds(rng, orch.config, orch.terrain, orch.bend, u_rng, v_rng)
    assert orch.clutter is not None
    return _assemble(orch, new, weeds, orch.clutter, orch.extra)


# --- trees removed and planted between days ------------------------------------------------


def changes_line(n_lines: int) -> int:
    """The line every later-day scenario scans (``repeat`` sees both its sides; ``reverse``,
    ``kidnap`` and ``stopreverse`` pass it too): where :func:`draw_changes` removes and plants.
    The second scanned alley's line (see :func:`treeloc.simulate.scenarios.scanned_alleys`)."""
    return 2 if n_lines >= 6 else 1


def _inner(line: NDArray, index: NDArray, ln: int) -> NDArray[np.int64]:
    """Positions of line ``ln`` but the two at each of its ends, in index order."""
    sel = np.flatnonzero(line == ln)
    sel = sel[np.argsort(index[sel])]
    return sel[2:-2]


def _reserve_gaps(kind: NDArray, line: NDArray, index: NDArray, ln: int, n: int, seed: int) -> None:
    """Make at least ``n`` inner positions of line ``ln`` gaps (in place), two positions or more
    from other gaps and small trees where there is room (so each is the gap of one tree)."""
    inner = _inner(line, index, ln)
    have = int(np.sum(kind[inner] == 2))
    if have >= n or inner.size == 0:
        return
    rng = np.random.default_rng([seed, 0x6A95])
    for i in rng.permutation(inner):
        if have >= n:
            break
        busy = inner[kind[inner] != 0]
        if kind[i] == 0 and np.all(np.abs(index[busy] - index[i]) >= 2):
            kind[i] = 2
            have += 1


@dataclass(frozen=True)
class Changes:
    """Trees removed and planted between the map day and a later day (tree ids, in order).

    ``removed`` were grown trees; ``stump`` (same length) tells whether each leaves a dead stump
    or a gap. ``planted`` were gaps and hold a young tree now.
    """

    removed: tuple[int, ...] = ()
    stump: tuple[bool, ...] = ()
    planted: tuple[int, ...] = ()

    def __len__(self) -> int:
        return len(self.removed) + len(self.planted)


#: fraction of removed trees that leave a dead stump rather than a gap
STUMP_FRACTION = 0.4


def draw_changes(orch: Orchard, k: int, orchard_seed: int) -> Changes:
    """``k`` grown trees to remove and ``k`` gaps to plant, drawn from the orchard seed alone.

    The draws are nested: the changes of ``k`` are the first ``k`` of those of any larger count,
    so surveys of later and later days can add changes. Both come from the inner positions of
    :func:`changes_line` first (plantings in its gaps, removals of grown trees two positions or
    more from gaps, small trees and each other first, then next to them), then of the other
    lines.

    Raises
    ------
    ValueError
        If the orchard has fewer than ``k`` such gaps or trees.
    """
    t = orch.trees
    rng = np.random.default_rng([orchard_seed, 0xC4A6])
    ln0 = changes_line(len(orch.line_v))
    lines = [ln0] + [ln for ln in range(len(orch.line_v)) if ln != ln0]
    gaps: list[int] = []
    trees: list[int] = []
    for ln in lines:
        inner = _inner(t.line, t.index, ln)
        gaps += [int(i) for i in rng.permutation(inner[t.kind[inner] == 2])]
        busy = list(inner[t.kind[inner] != 0])
        later = []
        for i in rng.permutation(inner[t.kind[inner] == 0]):
            if all(abs(int(t.index[i]) - int(t.index[j])) >= 2 for j in busy):
                trees.append(int(i))
                busy.append(i)
            else:
                later.append(int(i))
        trees += later  # then next to a gap: a wider gap
    if k > len(gaps) or k > len(trees):
        raise ValueError(f"this orchard has room for {min(len(gaps), len(trees))} changes, not {k}")
    removed = tuple(trees[:k])
    stump = tuple(bool(rng.uniform() < STUMP_FRACTION) for _ in range(len(trees)))[:k]
    return Changes(removed=removed, stump=stump, planted=tuple(gaps[:k]))


def young_tree(cfg: OrchardConfig, tree_id: int) -> TreeModel:
    """The young tree planted at position ``tree_id``: the same one on every later day."""
    rng = np.random.default_rng([int(tree_id), 0x9EED])
    if cfg.tree_model is TreeModelName.SIMPLE:
        return simple_tree(rng, cfg, small=True, width_mean_m=0.0)  # a small one: no width mean
    return small_tree(rng, cfg, height=(1.0, 2.0), width=(0.6, 1.4))


def _stump(orch: Orchard, i: int) -> Primitives:
    """What a removed tree may leave: its trunk cut off 0.2-0.6 m above ground (not a tree)."""
    t = orch.trees
    rng = np.random.default_rng([int(t.tree_id[i]), 0x57A3])
    r = t.trunk_radius[i] if t.trunk_radius[i] > 0 else 0.1
    foot = np.array([[t.x[i], t.y[i], t.ground_z[i] - 0.2]])
    return _solid(foot, np.array([r]), np.array([rng.uniform(0.4, 0.8)]), -1, Surface.CLUTTER.value)


def edit_trees(orch: Orchard, changes: Changes) -> Orchard:
    """The orchard with ``changes.removed`` gone (gaps, or dead stumps) and young trees at
    ``changes.planted``; kinds become ``missing`` and ``small``; everything else is kept."""
    models = list(orch.models)
    kind = orch.trees.kind.copy()
    extra = [orch.extra] if orch.extra is not None else []
    for i, stump in zip(
        changes.removed, changes.stump or (False,) * len(changes.removed), strict=True
    ):
        if stump:
            extra.append(_stump(orch, i))
        models[i] = None
        kind[i] = KIND_CODES[TreeKind.MISSING]
    for i in changes.planted:
        models[i] = young_tree(orch.config, int(orch.trees.tree_id[i]))
        kind[i] = KIND_CODES[TreeKind.SMALL]
    weeds = orch.primitives.select(orch.primitives.surface == Surface.WEED.value)
    base = replace(orch, trees=replace(orch.trees, kind=kind))
    assert orch.clutter is not None
    return _assemble(base, models, weeds, orch.clutter, Primitives.concat(extra) if extra else None)
