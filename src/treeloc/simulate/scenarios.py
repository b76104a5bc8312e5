"""Scenario layouts and the composer :func:`simulate`.

Alleys are numbered by the line below them: alley ``a`` lies between lines ``a`` and ``a+1``.
Facing +u (index increasing) in alley ``a`` the right-looking LiDAR sees line ``a`` (from its
``left`` side); facing -u it sees line ``a+1`` (from its ``right`` side). The scanned alleys are
1..n_lines-3 for a full orchard (so the outermost lines only appear through gaps) and all
alleys for ``--small``.

* ``map`` / ``dense``: every scanned alley in both directions, a serpentine then a second
  serpentine in the opposite directions (paper d1: the outer two lines from one side, the
  inner ones from both). Orchard (geo) frame.
* ``repeat``: the two sides of line ``A0 + 1`` (paper's B, C): alley ``A1`` facing +u, U-turn,
  alley ``A0`` facing -u. Another day: crowns changed a little, new weeds, new speed profile,
  odometry frame with drift.
* ``reverse``: alley ``A1`` facing +u but driven backwards in reverse gear (same side as the
  repeat's first pass, trees passed in decreasing index order). Odometry frame.
* ``kidnap``: starts halfway along alley ``A1`` facing +u, U-turns into alley ``A2`` facing -u.
  Odometry frame.
* ``stopreverse``: field driving on line ``A0 + 1``: alley ``A0`` facing -u, U-turn, alley ``A1``
  facing +u to its end, a 2 s stop, then back along the same alley in reverse gear, still facing
  +u (three passes: the last two see the same side, in opposite orders). Odometry frame.

With the LiDAR on the vehicle's left (``sensor_side=-1``) every pass is driven the other way
along its alley (headings negated, the route mirrored along the rows), so each scenario sees the
same sides of the same lines as with the LiDAR on the right.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray

from treeloc.simulate.config import (
    Gear,
    OrchardConfig,
    Scenario,
    SensorConfig,
    SensorSide,
    VehicleConfig,
    default_orchard_config,
    default_rate_hz,
)
from treeloc.simulate.frames import FrameTransform, SiteToOrchard
from treeloc.simulate.orchard import (
    KIND_NAMES,
    Changes,
    Orchard,
    build_orchard,
    day_changes,
    draw_changes,
    edit_trees,
)
from treeloc.simulate.raycast import GROUND_HIT, build_grid, cast_scans, hit_points
from treeloc.simulate.route import PassPlan, build_path, drive, poses_at
from treeloc.survey import Survey, Trajectory

_SCENARIO_CODE = {s: i for i, s in enumerate(Scenario)}
SCAN_CHUNK = 8192


@dataclass(frozen=True)
class Truth:
    """Ground truth of one simulated survey.

    trees : columns of ``truth/trees.csv`` (one row per tree position of the orchard).
    passes : columns of ``truth/passes.csv`` (one row per row pass).
    observations : columns of ``truth/observations.csv`` (trees in the order each pass passes them).
    point_tree_id : (N,) int32 tree id per point, -1 not a tree. point_surface : (N,) uint8.
    frame : survey frame <-> orchard frame. site : site frame -> orchard frame.
    orchard : the scene as simulated for this survey (site frame, with this day's changes).
    changes : columns of ``truth/changes.csv`` (trees removed and planted since the map day,
        see :func:`simulate`), or None when the survey has no changes.
    scan_time, scan_speed, scan_site_xyz, scan_pass_id : per scan (S,): start time, vehicle
        speed (m/s), sensor position (site frame), row pass (-1 in turns).
    """

    trees: dict[str, NDArray]
    passes: dict[str, NDArray]
    observations: dict[str, NDArray]
    point_tree_id: NDArray[np.int32]
    point_surface: NDArray[np.uint8]
    frame: FrameTransform
    site: SiteToOrchard
    orchard: Orchard
    scan_time: NDArray[np.float64] = field(repr=False, default_factory=lambda: np.zeros(0))
    scan_speed: NDArray[np.float64] = field(repr=False, default_factory=lambda: np.zeros(0))
    scan_site_xyz: NDArray[np.float64] = field(repr=False, default_factory=lambda: np.zeros((0, 3)))
    scan_pass_id: NDArray[np.int32] = field(
        repr=False, default_factory=lambda: np.zeros(0, np.int32)
    )
    changes: dict[str, NDArray] | None = None


@dataclass(frozen=True)
class Simulation:
    """A simulated survey and its truth; :func:`write_survey` puts it on disk."""

    scenario: Scenario
    orchard_seed: int
    seed: int
    survey: Survey
    truth: Truth
    sensor: SensorConfig
    small: bool
    vehicle: VehicleConfig = field(default_factory=VehicleConfig)
    orchard_config: OrchardConfig = field(default_factory=OrchardConfig)
    changes: int = 0

    def to_orchard_frame(
        self, xy: NDArray[np.float64], time: NDArray[np.float64]
    ) -> NDArray[np.float64]:
        """Survey-frame coordinates (n,2|3) *relative to* ``survey.origin`` at times (n,) ->
        orchard frame."""
        xy = np.asarray(xy, dtype=np.float64)
        absolute = xy + self.survey.origin[: xy.shape[1]]
        return self.truth.frame.to_orchard(absolute, time)


def scanned_alleys(n_lines: int) -> list[int]:
    return list(range(1, n_lines - 2)) if n_lines >= 6 else list(range(n_lines - 1))


#: the stop of ``stopreverse`` before it drives back, seconds
STOPREVERSE_STOP_S = 2.0


def plan_passes(
    scenario: Scenario, orch: Orchard, headland_m: float, sensor_side: int = 1
) -> list[PassPlan]:
    """Row passes of a scenario (see the module docstring)."""
    plans = _plan_right(scenario, orch, headland_m)
    if sensor_side > 0:
        return plans
    mid = orch.u_range[0] + orch.u_range[1]
    return [
        replace(p, heading=-p.heading, u_from=mid - p.u_from, u_to=mid - p.u_to, sensor_side=-1)
        for p in plans
    ]


def _plan_right(scenario: Scenario, orch: Orchard, headland_m: float) -> list[PassPlan]:
    alleys = scanned_alleys(len(orch.line_v))
    u0 = orch.u_range[0] - headland_m + 6.0
    u1 = orch.u_range[1] + headland_m - 6.0

    def fwd(a: int, h: int) -> PassPlan:
        return PassPlan(a, h, Gear.FORWARD, u0 if h > 0 else u1, u1 if h > 0 else u0)

    if scenario in (Scenario.MAP, Scenario.DENSE, Scenario.CROWDED):
        m = len(alleys)
        first = [(alleys[j], 1 if j % 2 == 0 else -1) for j in range(m)]
        order = list(range(m)) if m % 2 == 1 else list(range(1, m)) + [0]
        second = [(alleys[j], -first[j][1]) for j in order]
        return [fwd(a, h) for a, h in first + second]
    a0, a1 = alleys[0], alleys[1]
    if scenario is Scenario.REPEAT:
        return [fwd(a1, 1), fwd(a0, -1)]
    if scenario is Scenario.REVERSE:
        return [PassPlan(a1, 1, Gear.REVERSE, u1, u0)]
    if scenario is Scenario.KIDNAP:
        a2 = alleys[2] if len(alleys) > 2 else a0
        mid = 0.5 * (u0 + u1)
        return [PassPlan(a1, 1, Gear.FORWARD, mid, u1), fwd(a2, -1)]
    if scenario is Scenario.STOPREVERSE:
        back = PassPlan(a1, 1, Gear.REVERSE, u1, u0, stop_s=STOPREVERSE_STOP_S)
        return [fwd(a0, -1), fwd(a1, 1), back]
    raise ValueError(f"unknown scenario {scenario!r}")


def ray_directions(sensor: SensorConfig) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Unit rays (J,3) in the vehicle frame (x fwd, y left, z up) from straight down to straight
    up through the right, and each ray's time offset (J,) within the mirror sweep."""
    half = 0.5 * sensor.fov_deg
    n = int(round(sensor.fov_deg / sensor.angular_resolution_deg)) + 1
    ang = np.deg2rad(np.linspace(-half, half, n))
    dirs = np.column_stack([np.zeros(n), -np.cos(ang), np.sin(ang)])
    dt = (np.rad2deg(ang) + half) / (360.0 * sensor.mirror_rev_hz)
    return dirs, dt


def _odometry_frame(
    rng: np.random.Generator, anchor: NDArray[np.float64], t_ref: float
) -> FrameTransform:
    ang = rng.uniform(0, 2 * np.pi)
    rate = rng.uniform(0.002, 0.006)
    return FrameTransform(
        theta0_rad=float(rng.uniform(-np.pi, np.pi)),
        omega_rad_s=float(rng.choice([-1.0, 1.0]) * rng.uniform(2e-5, 6e-5)),
        anchor=(float(anchor[0]), float(anchor[1]), float(anchor[2])),
        shift=(float(rng.uniform(-50, 50)), float(rng.uniform(-50, 50))),
        drift_m_s=(float(rate * np.cos(ang)), float(rate * np.sin(ang))),
        dz_m_s=float(rng.normal(0, 2e-4)),
        t_ref=float(t_ref),
    )


def simulate(
    scenario: Scenario | str = Scenario.MAP,
    orchard_seed: int = 0,
    seed: int = 0,
    small: bool = False,
    rate_hz: float | None = None,
    angular_resolution_deg: float = 1.0,
    range_noise_m: float = 0.02,
    orchard_config: OrchardConfig | None = None,
    vehicle: VehicleConfig | None = None,
    sensor_side: int = 1,
    plans: list[PassPlan] | None = None,
    changes: int = 0,
) -> Simulation:
    """Simulate one survey of the orchard drawn from ``orchard_seed``.

    Parameters
    ----------
    scenario : which survey (:class:`Scenario`).
    orchard_seed : the orchard (trees, ids, terrain, geo-reference); shared by all scenarios
        except ``dense``, which draws a harder orchard from the same seed.
    seed : the survey (speed profile, wobble, noise, the day's tree changes, odometry frame).
    small : a tiny orchard (4 lines x 10 positions) for tests.
    rate_hz : scans per second (<= 75); default 20 (6 with ``small``).
    angular_resolution_deg : 0.5 or 1.
    range_noise_m : standard deviation of the range noise.
    sensor_side : +1 the LiDAR looks to the vehicle's right, -1 to its left.
    plans : a route of one's own instead of the scenario's (the scenario still chooses the
        frame and the day's changes); their ``sensor_side`` is set to ``sensor_side``.
    changes : trees removed and young trees planted since the map day, ``changes`` of each
        (:func:`~treeloc.simulate.orchard.draw_changes`: drawn from the orchard seed alone,
        nested, on the line every later-day scenario scans first). The survey is then of a
        later day whatever the scenario; ``truth.changes`` says what changed.

    Returns
    -------
    Simulation with ``survey`` (points float64 relative to ``survey.origin``) and ``truth``.
    """
    scenario = Scenario(scenario)
    sensor = SensorConfig(
        rate_hz=default_rate_hz(small) if rate_hz is None else rate_hz,
        angular_resolution_deg=angular_resolution_deg,
        range_noise_m=range_noise_m,
        side=SensorSide.RIGHT if sensor_side > 0 else SensorSide.LEFT,
    )
    vehicle = vehicle or VehicleConfig()
    ocfg = orchard_config or default_orchard_config(scenario, small)
    base = build_orchard(orchard_seed, ocfg, guarantee_kinds=small)
    rng = np.random.default_rng([seed, _SCENARIO_CODE[scenario], orchard_seed, 0x51A])
    odometry = scenario in (
        Scenario.REPEAT,
        Scenario.REVERSE,
        Scenario.KIDNAP,
        Scenario.STOPREVERSE,
    )
    changed = draw_changes(base, int(changes), orchard_seed) if changes else None
    if changed is not None:
        base = edit_trees(base, changed)
    orch = day_changes(base, rng) if odometry or changed is not None else base
    g = orch.geo_offset
    site = SiteToOrchard(orch.bearing_rad, (float(g[0]), float(g[1]), float(g[2])))

    # --- route, motion, scan poses (site frame)
    side = 1 if sensor_side > 0 else -1
    if plans is None:
        plans = plan_passes(scenario, orch, vehicle.headland_m, side)
    else:
        plans = [replace(p, sensor_side=side) for p in plans]
    path = build_path(orch, plans)
    t0 = float(np.round(rng.uniform(1.0e5, 5.0e5), 3))
    motion = drive(path, vehicle, rng, t0)
    t_end = float(motion.t[-1])
    traj_t = (
        t0 + np.arange(int((t_end - t0) * vehicle.trajectory_rate_hz)) / vehicle.trajectory_rate_hz
    )
    traj = poses_at(motion, orch, traj_t, sensor.mount_height_m)
    dirs, ray_dt = ray_directions(sensor)
    sweep_mid = 0.5 * float(ray_dt[-1])
    scan_t = t0 + np.arange(int((t_end - t0 - 2 * sweep_mid) * sensor.rate_hz)) / sensor.rate_hz
    scans = poses_at(motion, orch, scan_t + sweep_mid, sensor.mount_height_m)
    # A LiDAR on the left is the right one mirrored in the vehicle's x-z plane: cast the same
    # rays through the rotation with its y column negated (R diag(1, -1, 1) maps the right-hand
    # rays onto the left-hand ones, and the caster's footprint, -R[:, 1], onto the left).
    scan_rot = scans.R if side > 0 else scans.R * np.array([1.0, -1.0, 1.0])

    # --- ray casting
    prim = orch.primitives
    bc, br = prim.bounding_spheres()
    cell = max(4.0, float(br.max()) + 1.5)
    start, items, gorigin, nx, ny = build_grid(bc, cell)
    noise_seed = int(rng.integers(0, 2**62))
    ranges, hits = [], []
    for a in range(0, len(scan_t), SCAN_CHUNK):
        b = min(a + SCAN_CHUNK, len(scan_t))
        r, h = cast_scans(
            scans.xyz[a:b],
            scan_rot[a:b],
            np.arange(a, b, dtype=np.int64),
            dirs,
            prim.center,
            prim.axes,
            prim.yaw,
            prim.kind,
            prim.extinction,
            prim.clip,
            bc,
            br,
            start,
            items,
            gorigin,
            cell,
            nx,
            ny,
            orch.terrain.params,
            orch.terrain.lipschitz,
            sensor.max_range_m,
            sensor.range_noise_m,
            noise_seed,
        )
        ranges.append(r)
        hits.append(h)
    rr = np.concatenate(ranges) if ranges else np.zeros((0, len(dirs)), np.float32)
    hh = np.concatenate(hits) if hits else np.zeros((0, len(dirs)), np.int32)
    si, ji = np.nonzero(hh != -2)
    rng_m = rr[si, ji].astype(np.float64)
    pts_site = hit_points(scans.xyz, scan_rot, dirs, si, ji, rng_m)
    ptime = scan_t[si] + ray_dt[ji]
    hit = hh[si, ji]
    is_prim = hit != GROUND_HIT
    tree_id = np.full(len(hit), -1, np.int32)
    surface = np.zeros(len(hit), np.uint8)
    tree_id[is_prim] = prim.tree[hit[is_prim]]
    surface[is_prim] = prim.surface[hit[is_prim]]

    # --- frames: site -> orchard -> survey
    pts_orch = site.apply(pts_site)
    traj_orch = site.apply(traj.xyz)
    if odometry:
        frame = _odometry_frame(rng, traj_orch[0], t0)
    else:
        frame = FrameTransform()
    pts = frame.from_orchard(pts_orch, ptime)
    traj_xyz = frame.from_orchard(traj_orch, traj_t)
    yaw = traj.rpy[:, 2] + orch.bearing_rad + frame.theta(traj_t)
    origin = np.round(traj_xyz[0]) if not odometry else np.zeros(3)
    rpy = np.column_stack([traj.rpy[:, 0], traj.rpy[:, 1], yaw])
    survey = Survey(
        xyz=pts - origin,
        gps_time=ptime,
        trajectory=Trajectory(time=traj_t, xyz=traj_xyz - origin, rpy=rpy),
        origin=origin.astype(np.float64),
        sensor_side=side,
        sources=(f"simulate:{scenario.value}:orchard_seed={orchard_seed}:seed={seed}",),
    )
    passes, observations, t_seen = _pass_tables(plans, motion, orch, frame, site)
    trees = _tree_table(orch, frame, site, t_seen, t0)
    table = _changes_table(changed, trees) if changed is not None else None
    truth = Truth(
        trees,
        passes,
        observations,
        tree_id,
        surface,
        frame,
        site,
        orch,
        scan_t,
        scans.speed,
        scans.xyz,
        scans.pass_id,
        table,
    )
    return Simulation(
        scenario, orchard_seed, seed, survey, truth, sensor, small, vehicle, ocfg, int(changes)
    )


#: columns of ``truth/passes.csv`` (the simulated row passes)
PASS_COLUMNS = (
    "pass_id",
    "t_start",
    "t_end",
    "line",
    "side",
    "gear",
    "direction",
    "alley",
    "x0",
    "y0",
    "x1",
    "y1",
    "n_trees",
)


def _pass_tables(plans, motion, orch: Orchard, frame: FrameTransform, site: SiteToOrchard):
    cols: dict[str, list] = {k: [] for k in PASS_COLUMNS}
    obs: dict[str, list] = {
        k: [] for k in ("pass_id", "order", "tree_id", "line", "index", "time", "kind")
    }
    t_seen = np.full(len(orch.trees), np.nan)
    tr = orch.trees
    for i, p in enumerate(plans):
        sel = motion.pass_id == i
        ts = motion.t[sel]
        us = orch.bend.to_row(motion.xy[sel])[:, 0]
        xy = motion.xy[sel]
        ends = np.array([[xy[0, 0], xy[0, 1], 0.0], [xy[-1, 0], xy[-1, 1], 0.0]])
        e = frame.from_orchard(site.apply(ends)[:, :2], np.array([ts[0], ts[-1]]))
        on_line = np.flatnonzero(tr.line == p.line)
        # time the scan plane crosses each trunk (u is monotonic along a pass)
        uu = us * p.motion
        within = on_line[(tr.u[on_line] * p.motion >= uu[0]) & (tr.u[on_line] * p.motion <= uu[-1])]
        tt = np.interp(tr.u[within] * p.motion, uu, ts)
        order = np.argsort(tt)
        within, tt = within[order], tt[order]
        for k, (ti, tim) in enumerate(zip(within, tt, strict=True)):
            obs["pass_id"].append(i)
            obs["order"].append(k)
            obs["tree_id"].append(int(tr.tree_id[ti]))
            obs["line"].append(int(tr.line[ti]))
            obs["index"].append(int(tr.index[ti]))
            obs["time"].append(float(tim))
            obs["kind"].append(KIND_NAMES[int(tr.kind[ti])])
            if np.isnan(t_seen[ti]):
                t_seen[ti] = tim
        for col, val in (
            ("pass_id", i),
            ("t_start", float(ts[0])),
            ("t_end", float(ts[-1])),
            ("line", p.line),
            ("side", p.side),
            ("gear", p.gear.value),
            ("direction", "increasing" if p.motion > 0 else "decreasing"),
            ("alley", p.alley),
            ("x0", e[0, 0]),
            ("y0", e[0, 1]),
            ("x1", e[1, 0]),
            ("y1", e[1, 1]),
            ("n_trees", int(np.sum(tr.kind[within] != 2))),
        ):
            cols[col].append(val)
    return (
        {k: np.asarray(v) for k, v in cols.items()},
        {k: np.asarray(v) for k, v in obs.items()},
        t_seen,
    )


def _tree_table(orch: Orchard, frame: FrameTransform, site: SiteToOrchard, t_seen, t0: float):
    tr = orch.trees
    base = np.column_stack([tr.x, tr.y, tr.ground_z])
    o = site.apply(base)
    seen = ~np.isnan(t_seen)
    t = np.where(seen, t_seen, t0)
    s = frame.from_orchard(o, t)
    return {
        "tree_id": tr.tree_id,
        "line": tr.line,
        "index": tr.index,
        "x": s[:, 0],
        "y": s[:, 1],
        "z": s[:, 2],
        "height": tr.height,
        "width": tr.width,
        "depth": tr.depth,
        "kind": np.array([KIND_NAMES[int(k)] for k in tr.kind]),
        "seen": seen,
        "time": t,
        "orchard_x": o[:, 0],
        "orchard_y": o[:, 1],
        "orchard_z": o[:, 2],
        "trunk_radius": tr.trunk_radius,
        "crown_lo": tr.crown_lo,
        "crown_hi": tr.crown_hi,
    }


def _changes_table(changes: Changes, trees: dict[str, NDArray]) -> dict[str, NDArray]:
    """``truth/changes.csv``: one row per removed or planted tree, in the orchard (map) frame
    and in this survey's frame (at the time the survey passes it, as ``trees.csv``)."""
    ids = np.array(changes.removed + changes.planted, dtype=np.int64)
    n_rem = len(changes.removed)
    remains = ["stump" if st else "gap" for st in changes.stump] + [""] * len(changes.planted)
    return {
        "tree_id": ids,
        "change": np.array(["removed"] * n_rem + ["planted"] * len(changes.planted)),
        "remains": np.array(remains, dtype=object),
        "line": np.asarray(trees["line"])[ids],
        "index": np.asarray(trees["index"])[ids],
        "orchard_x": np.asarray(trees["orchard_x"])[ids],
        "orchard_y": np.asarray(trees["orchard_y"])[ids],
        "x": np.asarray(trees["x"])[ids],
        "y": np.asarray(trees["y"])[ids],
        "seen": np.asarray(trees["seen"])[ids],
    }
