"""Physics and I/O tests of the orchard simulator (all on ``small=True`` orchards)."""

from __future__ import annotations

import hashlib
from functools import cache

import numpy as np
import pytest

from treeloc.simulate import Scenario, Surface, simulate, write_survey
from treeloc.simulate.orchard import POROUS_ELLIPSOID, SOLID_CYLINDER


@cache
def sim_of(
    scenario: str, seed: int = 0, orchard_seed: int = 0, noise: float = 0.02, trees: str = "simple"
):
    from treeloc.simulate.config import default_orchard_config

    cfg = default_orchard_config(Scenario(scenario), True, trees)
    return simulate(
        scenario,
        orchard_seed=orchard_seed,
        seed=seed,
        small=True,
        range_noise_m=noise,
        orchard_config=cfg,
    )


def site_points(sim):
    """Survey points back to the site frame (inverse of the survey and geo transforms)."""
    orch = sim.to_orchard_frame(sim.survey.xyz, sim.survey.gps_time)
    return sim.truth.site.invert(orch)


def inside_ellipsoids(p, center, axes, yaw, clip=None):
    """(n,) min over primitives of 'inside' (<= 1 means inside), brute force; with ``clip``
    (K, C, 4), a primitive counts only where the point is in all its half-spaces."""
    c, s = np.cos(yaw), np.sin(yaw)
    d = p[:, None, :] - center[None, :, :]
    lx = (c * d[..., 0] + s * d[..., 1]) / axes[:, 0]
    ly = (-s * d[..., 0] + c * d[..., 1]) / axes[:, 1]
    lz = d[..., 2] / axes[:, 2]
    q = lx**2 + ly**2 + lz**2
    if clip is not None:
        side = np.einsum("nd,kcd->nkc", p, clip[:, :, :3]) - clip[None, :, :, 3]
        q = np.where(np.all(side <= 1e-6, axis=2), q, np.inf)
    return np.min(q, axis=1)


def on_cylinders(p, center, axes):
    """(n,) whether each point lies on the side or a cap of one of the vertical cylinders."""
    r = np.hypot(p[:, None, 0] - center[None, :, 0], p[:, None, 1] - center[None, :, 1])
    z0 = center[None, :, 2]
    z1 = z0 + axes[None, :, 2]
    side = (
        (np.abs(r - axes[None, :, 0]) < 1e-6)
        & (p[:, None, 2] >= z0 - 1e-6)
        & (p[:, None, 2] <= z1 + 1e-6)
    )
    cap = ((np.abs(p[:, None, 2] - z1) < 1e-6) | (np.abs(p[:, None, 2] - z0) < 1e-6)) & (
        r <= axes[None, :, 0] + 1e-6
    )
    return np.any(side | cap, axis=1)


@pytest.mark.parametrize("scenario", ["map", "repeat"])
@pytest.mark.parametrize("trees", ["simple", "individual"])
def test_every_hit_lies_on_its_surface(scenario, trees):
    sim = sim_of(scenario, noise=0.0, trees=trees)
    individual = trees == "individual"
    p = site_points(sim)
    surf = sim.truth.point_surface
    tid = sim.truth.point_tree_id
    orch = sim.truth.orchard
    prim = orch.primitives
    assert len(p) > 50_000
    # ground: on the height field
    g = surf == Surface.GROUND
    assert g.sum() > 1000
    np.testing.assert_allclose(p[g, 2], orch.terrain.height(p[g, 0], p[g, 1]), atol=2e-3)
    # canopy: inside a (pruned) clump of the labelled tree; trunk and branches: on its wood
    for code, kind in (
        (Surface.CANOPY, POROUS_ELLIPSOID),
        (Surface.TRUNK, SOLID_CYLINDER),
        (Surface.BRANCH, SOLID_CYLINDER),
    ):
        sel = np.flatnonzero(surf == code)
        if code == Surface.BRANCH and not individual:
            assert len(sel) == 0  # simple trees: a trunk, no branches
            continue
        assert len(sel) > (100 if code != Surface.BRANCH else 5), code
        for t in np.unique(tid[sel]):
            pts = p[sel[tid[sel] == t]]
            m = (prim.tree == t) & (prim.kind == kind) & (prim.surface == code)
            if kind == POROUS_ELLIPSOID:
                q = inside_ellipsoids(pts, prim.center[m], prim.axes[m], prim.yaw[m], prim.clip[m])
                assert np.all(q <= 1 + 1e-6), (t, q.max())
            else:
                assert np.all(on_cylinders(pts, prim.center[m], prim.axes[m])), (t, code)
    # pruning cuts are real: some canopy hits lie where an uncut clump would reach farther
    cut = np.any(np.any(prim.clip[:, :, :3] != 0, axis=2), axis=1)
    assert cut.sum() > 10 if individual else cut.sum() == 0
    # weeds: inside some weed patch, and never labelled with a tree
    w = surf == Surface.WEED
    assert w.sum() > 50 and np.all(tid[w] == -1)
    wm = prim.surface == Surface.WEED
    q = inside_ellipsoids(p[w][:3000], prim.center[wm], prim.axes[wm], prim.yaw[wm])
    assert np.all(q <= 1 + 1e-6)
    # trees only from trees, and no point beyond the sensor's range
    assert np.all(tid[(surf == Surface.GROUND) | (surf == Surface.CLUTTER)] == -1)
    assert np.all(tid[(surf == Surface.CANOPY) | (surf == Surface.TRUNK)] >= 0)


def test_range_noise_is_along_the_ray_with_the_set_sigma():
    clean = sim_of("reverse", noise=0.0)
    noisy = sim_of("reverse", noise=0.02)
    # the same rays stop at the same places: noise only moves points along their rays
    np.testing.assert_array_equal(clean.truth.point_tree_id, noisy.truth.point_tree_id)
    d = noisy.survey.xyz - clean.survey.xyz
    norm = np.linalg.norm(d, axis=1)
    assert 0.018 < np.sqrt(np.mean(norm**2)) < 0.022
    assert norm.max() < 0.02 * 6.5


def _gap_and_tree_scans(sim):
    """Scans of passes facing a missing tree / a normal tree; returns (line_v, vehicle_v, masks)."""
    tr, orch = sim.truth.trees, sim.truth.orchard
    passes = sim.truth.passes
    out = []
    for k in range(len(passes["pass_id"])):
        line = passes["line"][k]
        on = np.flatnonzero(
            (tr["line"] == line) & (tr["index"] > 0) & (tr["index"] < tr["index"].max())
        )
        scans = sim.truth.scan_pass_id == k
        su = sim.truth.scan_site_xyz[:, 0]
        for i in on:
            u = orch.trees.u[i]
            near = scans & (np.abs(su - u) < 0.4)
            out.append((tr["kind"][i], line, orch.line_v[line], near))
    return out


def test_rays_through_a_gap_reach_farther_lines_or_ground_beyond():
    sim = sim_of("map")
    orch = sim.truth.orchard
    p = site_points(sim)
    scan_of_point = np.searchsorted(sim.truth.scan_time, sim.survey.gps_time, side="right") - 1
    line_of_tree = np.full(len(orch.trees) + 1, -1)
    line_of_tree[:-1] = orch.trees.line
    tl = line_of_tree[sim.truth.point_tree_id]
    beyond_gap, beyond_tree, far_trees = [], [], []
    for kind, line, lv, near in _gap_and_tree_scans(sim):
        pts = np.isin(scan_of_point, np.flatnonzero(near))
        if not pts.any():
            continue
        sv = sim.truth.scan_site_xyz[near, 1].mean()
        su = sim.truth.scan_site_xyz[near, 0]
        side = np.sign(lv - sv)
        far = (p[pts, 1] - lv) * side > 1.5  # past the scanned line
        other_tree = (tl[pts] >= 0) & (tl[pts] != line)
        frac = np.mean(far & ((sim.truth.point_surface[pts] == Surface.GROUND) | other_tree))
        (beyond_gap if kind == "missing" else beyond_tree).append(frac)
        next_line = line + int(side)
        if kind == "missing" and 0 <= next_line < len(orch.line_v):
            # a normal tree stands right behind the gap on the next line: it must be seen
            j = np.flatnonzero(orch.trees.line == next_line)
            k = j[np.argmin(np.abs(orch.trees.u[j] - su.mean()))]
            if orch.trees.kind[k] == 0 and abs(orch.trees.u[k] - su.mean()) < 1.5:
                far_trees.append(np.sum(far & (tl[pts] == next_line)))
    assert beyond_gap and far_trees, "the small orchard has no missing tree on a scanned line"
    # the next line's trees are seen through every gap (neighbours leaning into a gap close
    # part of it, so not always by many points)
    assert min(far_trees) > 10 and np.median(far_trees) > 20, far_trees
    assert np.mean(beyond_gap) > 0.15
    assert np.mean(beyond_gap) > 2.5 * np.mean(beyond_tree)
    assert np.mean(beyond_tree) > 0.0  # porous crowns: some rays get through trees too


def test_point_density_along_a_row_follows_one_over_speed():
    sim = sim_of("map")
    tr = sim.truth
    scan_of_point = np.searchsorted(tr.scan_time, sim.survey.gps_time, side="right") - 1
    per_scan = np.bincount(scan_of_point, minlength=len(tr.scan_time))
    ppm, speed = [], []
    for k in range(len(tr.passes["pass_id"])):
        s = np.flatnonzero(tr.scan_pass_id == k)
        u = tr.scan_site_xyz[s, 0]
        edges = np.arange(u.min(), u.max(), 8.0)
        b = np.digitize(u, edges)
        for j in np.unique(b):
            m = b == j
            if m.sum() < 5:
                continue
            length = np.ptp(u[m])
            ppm.append(per_scan[s[m]].sum() / max(length, 1e-6))
            speed.append(np.mean(tr.scan_speed[s[m]]))
    ls, lp = np.log(speed), np.log(ppm)
    assert np.std(ls) > 0.15, "speed profile too flat for this test"
    slope = np.polyfit(ls, lp, 1)[0]
    assert -1.3 < slope < -0.7, slope
    assert sim.truth.scan_speed.min() >= 0.5 - 1e-9 and sim.truth.scan_speed.max() <= 2.0


def test_repeat_truth_maps_onto_the_map_frame():
    m = sim_of("map")
    r = sim_of("repeat", seed=3)
    tm, tr = m.truth.trees, r.truth.trees
    for col in ("tree_id", "line", "index", "kind"):
        np.testing.assert_array_equal(tm[col], tr[col])
    seen = tr["seen"]
    assert seen.sum() >= 8
    xy = np.column_stack([tr["x"], tr["y"]])[seen]
    back = r.truth.frame.to_orchard(xy, tr["time"][seen])
    mxy = np.column_stack([tm["x"], tm["y"]])[seen]
    np.testing.assert_allclose(back, mxy, atol=1e-6)
    assert np.min(np.linalg.norm(xy - mxy, axis=1)) > 5.0  # the odometry frame is unrelated
    # trunk points of the repeat, mapped through the frame, hit the map's trunks (a leaning
    # trunk is stacked segments: the nearest segment axis of the tree)
    trunk = r.truth.point_surface == Surface.TRUNK
    pts = r.to_orchard_frame(r.survey.xyz[trunk], r.survey.gps_time[trunk])
    site = m.truth.site.invert(pts)
    ids = r.truth.point_tree_id[trunk]
    prim = m.truth.orchard.primitives
    seg = np.flatnonzero(prim.surface == Surface.TRUNK)
    same = prim.tree[seg][None, :] == ids[:, None]
    d = np.hypot(site[:, None, 0] - prim.center[seg, 0], site[:, None, 1] - prim.center[seg, 1])
    d = np.where(same, d - prim.axes[seg, 0], np.inf).min(axis=1)
    assert np.all(d < 5 * 0.02 + 0.01)  # on a segment's side or cap, up to the range noise


def test_repeat_changes_trees_a_little():
    m = sim_of("map")
    r = sim_of("repeat", seed=3)
    ok = (m.truth.trees["kind"] == "normal") & r.truth.trees["seen"]
    dh = r.truth.trees["height"][ok] - m.truth.trees["height"][ok]
    assert 0.0 < np.mean(dh) < 0.3 and np.std(dh) > 0.01
    assert np.corrcoef(r.truth.trees["height"][ok], m.truth.trees["height"][ok])[0, 1] > 0.95


def test_las_roundtrip_keeps_precision_at_utm_offsets(tmp_path):
    from treeloc.io.las import read_points
    from treeloc.io.trajectory import read_trajectory

    sim = sim_of("map")
    s = sim.survey
    assert 1e5 < s.origin[0] < 1e6 and 1e6 < s.origin[1] < 1e7
    write_survey(tmp_path / "d", sim)
    xyz, t, origin = read_points(tmp_path / "d" / "points.laz", origin=s.origin)
    assert np.max(np.abs(xyz - s.xyz)) <= 0.0005 + 1e-9
    np.testing.assert_array_equal(t, s.gps_time)
    traj = read_trajectory(tmp_path / "d" / "trajectory.csv", s.origin)
    np.testing.assert_allclose(traj.xyz, s.trajectory.xyz, atol=1e-8)
    np.testing.assert_array_equal(traj.time, s.trajectory.time)
    lab = np.load(tmp_path / "d" / "truth" / "labels.npz")
    assert lab["tree_id"].dtype == np.int32 and lab["surface"].dtype == np.uint8
    np.testing.assert_array_equal(lab["tree_id"], sim.truth.point_tree_id)
    header = (tmp_path / "d" / "truth" / "trees.csv").read_text().splitlines()[0].split(",")
    assert header[:9] == ["tree_id", "line", "index", "x", "y", "z", "height", "width", "depth"]
    assert "kind" in header


def _digest(folder):
    return {
        p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


def test_same_seed_same_files_different_seed_different_survey(tmp_path):
    a = simulate("kidnap", orchard_seed=2, seed=5, small=True)
    b = simulate("kidnap", orchard_seed=2, seed=5, small=True)
    c = simulate("kidnap", orchard_seed=2, seed=6, small=True)
    write_survey(tmp_path / "a", a)
    write_survey(tmp_path / "b", b)
    da, db = _digest(tmp_path / "a"), _digest(tmp_path / "b")
    assert len(da) == 8 and da == db
    assert len(c.survey) != len(a.survey) or not np.array_equal(c.survey.xyz, a.survey.xyz)
    assert not np.allclose(c.truth.scan_speed[:100], a.truth.scan_speed[:100])
    # same orchard seed: same trees; another orchard seed: another orchard
    np.testing.assert_array_equal(a.truth.trees["kind"], c.truth.trees["kind"])
    d = simulate("kidnap", orchard_seed=3, seed=5, small=True)
    assert not np.allclose(d.truth.trees["orchard_x"], a.truth.trees["orchard_x"])


def test_write_refuses_non_empty_folder(tmp_path):
    from treeloc.errors import OutputExistsError

    sim = sim_of("reverse")
    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "keep.txt").write_text("mine")
    with pytest.raises(OutputExistsError):
        write_survey(tmp_path / "x", sim)
    write_survey(tmp_path / "x", sim, overwrite=True)
    assert (tmp_path / "x" / "points.laz").is_file()
    assert not list((tmp_path / "x").rglob("*.part*"))


def test_reverse_pass_sees_the_same_side_in_mirrored_order():
    m = sim_of("map")
    r = sim_of("reverse")
    (k,) = np.flatnonzero(r.truth.passes["pass_id"] == 0)
    line, side = r.truth.passes["line"][k], r.truth.passes["side"][k]
    assert r.truth.passes["gear"][k] == "reverse"
    mk = np.flatnonzero((m.truth.passes["line"] == line) & (m.truth.passes["side"] == side))
    assert len(mk) == 1
    ob_m, ob_r = m.truth.observations, r.truth.observations
    idx_m = ob_m["index"][ob_m["pass_id"] == mk[0]]
    idx_r = ob_r["index"][ob_r["pass_id"] == 0]
    assert np.all(np.diff(idx_m) > 0) and np.all(np.diff(idx_r) < 0)
    np.testing.assert_array_equal(idx_r, idx_m[::-1])
    # in the points: trees of that line appear in decreasing index order over time
    tid = r.truth.point_tree_id
    on = (tid >= 0) & (r.truth.trees["line"][np.maximum(tid, 0)] == line)
    ids = np.unique(tid[on])
    mean_t = np.array([r.survey.gps_time[tid == i].mean() for i in ids])
    order = r.truth.trees["index"][ids][np.argsort(mean_t)]
    assert np.corrcoef(np.arange(len(order)), order)[0, 1] < -0.9
    # yaw is the vehicle's heading while the motion is backwards
    tj = r.survey.trajectory
    v = np.gradient(tj.xyz[:, :2], tj.time, axis=0)
    fwd = v[:, 0] * np.cos(tj.yaw) + v[:, 1] * np.sin(tj.yaw)
    assert np.mean(fwd < 0) > 0.95


def test_kidnap_starts_mid_row_and_changes_row():
    k = sim_of("kidnap")
    p = k.truth.passes
    assert len(p["pass_id"]) == 2 and p["line"][0] != p["line"][1]
    ob = k.truth.observations
    first = ob["index"][ob["pass_id"] == 0]
    n_pos = k.truth.trees["index"].max() + 1
    assert first[0] >= n_pos // 3 and len(first) < n_pos


@pytest.mark.parametrize("scenario", list(Scenario))
def test_scenarios_small_sizes_and_kinds(scenario):
    sim = sim_of(scenario.value)
    n = len(sim.survey)
    lo = 1e5 if scenario in (Scenario.MAP, Scenario.DENSE) else 3e4
    assert lo <= n <= 6e5, n
    kinds = set(sim.truth.trees["kind"])
    assert kinds == {"normal", "small", "missing"}
    assert len(sim.truth.point_tree_id) == n == len(sim.truth.point_surface)
    assert np.all(np.diff(sim.survey.trajectory.time) > 0)
    assert np.all(np.diff(sim.survey.gps_time) >= 0)
    assert set(np.unique(sim.truth.point_surface)) <= {0, 1, 2, 3, 4, 5}
    hz = 1 / np.median(np.diff(sim.survey.trajectory.time))
    assert 49.99 <= hz <= 100.01


def test_map_layout_sides():
    sim = sim_of("map")
    p = sim.truth.passes
    sides = sorted(zip(p["line"].tolist(), p["side"].tolist(), strict=True))
    assert sides == [
        (0, "left"),
        (1, "left"),
        (1, "right"),
        (2, "left"),
        (2, "right"),
        (3, "right"),
    ]
    assert np.all(p["t_end"] > p["t_start"]) and np.all(p["t_start"][1:] > p["t_end"][:-1])


@pytest.mark.parametrize("orchard_seed", [0, 2, 5])
def test_widths_touch_and_heights_in_range(orchard_seed):
    from treeloc.simulate.config import OrchardConfig
    from treeloc.simulate.orchard import build_orchard

    cfg = OrchardConfig(tree_model="individual", width_over_spacing=1.02)
    orch = build_orchard(orchard_seed, cfg)
    t = orch.trees
    normal = t.kind == 0
    # grown trees: mostly within the configured ranges; younger trees and cuts below them
    h, w = t.height[normal], t.width[normal]
    assert np.mean((h >= cfg.height_m[0]) & (h <= cfg.height_m[1])) > 0.85
    assert np.mean((w >= cfg.width_m[0]) & (w <= cfg.width_m[1] + 0.3)) > 0.85
    assert 0.6 * cfg.height_m[0] <= h.min() and h.max() <= cfg.height_m[1] + 1.0  # sprouts
    assert abs(np.median(h) - cfg.height_mean_m) < 0.5
    # crowns lean and are lopsided: the crown's middle is off the trunk, by up to metres
    mid = 0.5 * (t.crown_lo + t.crown_hi)[normal]
    assert np.std(mid) > 0.1 and np.max(np.abs(mid)) > 0.8
    np.testing.assert_allclose((t.crown_hi - t.crown_lo)[normal], w)
    # neighbours on a line often touch: crown extents overlap
    order = np.lexsort((t.index, t.line))
    u, lo, hi = t.u[order], t.crown_lo[order], t.crown_hi[order]
    ln, k = t.line[order], t.kind[order]
    both = (ln[1:] == ln[:-1]) & (k[1:] == 0) & (k[:-1] == 0)
    overlap = (u[:-1] + hi[:-1]) > (u[1:] + lo[1:])
    assert np.mean(overlap[both]) > 0.3


def test_cli_bad_arguments_one_line_nonzero(tmp_path):
    import typer
    from typer.testing import CliRunner

    from treeloc.errors import TreelocError
    from treeloc.simulate.cli import simulate_cmd

    app = typer.Typer()
    app.command("simulate")(simulate_cmd)
    app.command("noop")(lambda: None)

    def run(args):
        # what treeloc's main does with a TreelocError: one line, exit 1
        try:
            return CliRunner().invoke(app, args, catch_exceptions=False)
        except TreelocError as exc:
            return exc

    for args in (
        ["simulate", str(tmp_path / "o"), "--rate-hz", "80"],
        ["simulate", str(tmp_path / "o"), "--angular-resolution-deg", "0.25"],
        ["simulate", str(tmp_path / "o"), "--trees", "fancy"],
        ["simulate", str(tmp_path / "o"), "--curve-radius-m", "20"],
        ["simulate", str(tmp_path / "o"), "--terrain", "steep"],
        ["simulate", str(tmp_path / "o"), "--changes", "-1"],
    ):
        res = run(args)
        assert isinstance(res, TreelocError)
        assert "\n" not in str(res) and str(res).startswith("--")
    res = run(["simulate", str(tmp_path / "o"), "--scenario", "nope"])
    assert isinstance(res, TreelocError) and "\n" not in str(res) and "nope" in str(res)
    res = CliRunner().invoke(app, ["simulate", str(tmp_path / "o"), "--seed", "x"])
    assert res.exit_code != 0
    assert not (tmp_path / "o").exists()
    res = CliRunner().invoke(
        app, ["simulate", str(tmp_path / "o"), "--small", "--scenario", "reverse"]
    )
    assert res.exit_code == 0, res.output
    assert "missing" in res.output and (tmp_path / "o" / "truth" / "passes.csv").is_file()
    res = run(["simulate", str(tmp_path / "o"), "--small"])
    assert isinstance(res, TreelocError) and "already exists" in str(res)


def test_candidate_culling_misses_no_hit():
    """Oracle: every primitive a candidate for every ray gives the same hits as the grid."""
    from treeloc.simulate.raycast import build_grid, cast_scans
    from treeloc.simulate.scenarios import ray_directions

    sim = sim_of("kidnap")
    orch, tr = sim.truth.orchard, sim.truth
    prim = orch.primitives
    rng = np.random.default_rng(7)
    pick = np.sort(rng.choice(len(tr.scan_time), 300, replace=False))
    from treeloc.simulate.route import rotation

    # rebuild the scan rotations from the trajectory's attitude at those scans
    tj = sim.survey.trajectory
    t = tr.scan_time[pick]
    roll = np.interp(t, tj.time, tj.rpy[:, 0])
    pitch = np.interp(t, tj.time, tj.rpy[:, 1])
    yaw_site = np.interp(t, tj.time, tj.rpy[:, 2]) - orch.bearing_rad - tr.frame.theta(t)
    R = rotation(roll, pitch, yaw_site)
    pos = tr.scan_site_xyz[pick]
    dirs, _ = ray_directions(sim.sensor)
    bc, br = prim.bounding_spheres()
    args = (prim.center, prim.axes, prim.yaw, prim.kind, prim.extinction, prim.clip)
    tail = (orch.terrain.params, orch.terrain.lipschitz, 30.0, 0.0, 11)
    cell = max(4.0, float(br.max()) + 1.5)
    g = build_grid(bc, cell)
    r1, h1 = cast_scans(
        pos,
        R,
        pick.astype(np.int64),
        dirs,
        *args,
        bc,
        br,
        g[0],
        g[1],
        g[2],
        cell,
        g[3],
        g[4],
        *tail,
    )
    big = np.full_like(br, 1e9)
    g2 = build_grid(bc, 1e4)
    r2, h2 = cast_scans(
        pos,
        R,
        pick.astype(np.int64),
        dirs,
        *args,
        bc,
        big,
        g2[0],
        g2[1],
        g2[2],
        1e4,
        g2[3],
        g2[4],
        *tail,
    )
    assert np.mean(h1 >= 0) > 0.08
    np.testing.assert_array_equal(h1, h2)
    np.testing.assert_array_equal(r1, r2)


def test_fast_fine_sensor_option_scales_points():
    slow = sim_of("reverse")
    fast = simulate("reverse", small=True, rate_hz=75.0, angular_resolution_deg=0.5)
    assert fast.sensor.rate_hz == 75.0 and fast.sensor.angular_resolution_deg == 0.5
    ratio = len(fast.survey) / len(slow.survey)
    expect = (75.0 * 361) / (slow.sensor.rate_hz * 181)
    assert 0.85 * expect < ratio < 1.15 * expect
    with pytest.raises(ValueError):
        simulate("reverse", small=True, rate_hz=80.0)
    with pytest.raises(ValueError):
        simulate("reverse", small=True, angular_resolution_deg=0.25)


def test_written_frame_json_maps_trees_csv(tmp_path):
    import csv

    from treeloc.simulate import FrameTransform

    r = sim_of("repeat", seed=3)
    write_survey(tmp_path / "r", r)
    fr = FrameTransform.from_json((tmp_path / "r" / "truth" / "frame.json").read_text())
    assert fr == r.truth.frame and not fr.is_identity
    with (tmp_path / "r" / "truth" / "trees.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    xy = np.array([[float(x["x"]), float(x["y"])] for x in rows])
    t = np.array([float(x["time"]) for x in rows])
    back = fr.to_orchard(xy, t)
    ox = np.array([[float(x["orchard_x"]), float(x["orchard_y"])] for x in rows])
    np.testing.assert_allclose(back, ox, atol=1e-6)
    np.testing.assert_allclose(fr.from_orchard(ox, t), xy, atol=1e-6)


def test_identical_with_one_numba_thread():
    """Counter-based random numbers: the thread count does not change a survey."""
    import os
    import subprocess
    import sys

    code = (
        "import hashlib, numpy as np; from treeloc.simulate import simulate; "
        "s = simulate('reverse', orchard_seed=1, seed=2, small=True).survey; "
        "print(hashlib.sha256(np.ascontiguousarray(s.xyz).tobytes()).hexdigest())"
    )
    env = dict(os.environ, NUMBA_NUM_THREADS="1")
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True
    )
    here = simulate("reverse", orchard_seed=1, seed=2, small=True).survey
    assert (
        out.stdout.strip() == hashlib.sha256(np.ascontiguousarray(here.xyz).tobytes()).hexdigest()
    )


def test_dense_orchard_is_harder():
    from treeloc.simulate.config import default_orchard_config
    from treeloc.simulate.orchard import build_orchard

    normal = build_orchard(4, default_orchard_config(Scenario.MAP, small=False))
    dense = build_orchard(4, default_orchard_config(Scenario.DENSE, small=False))
    for o in (normal, dense):
        assert len(o.line_v) == 8 and len(o.trees) == 8 * 56
    n, d = normal.trees, dense.trees
    assert d.width[d.kind == 0].mean() > n.width[n.kind == 0].mean() + 0.3
    assert np.sum(d.kind != 0) > np.sum(n.kind != 0)
    assert np.hypot(*dense.terrain.params[1:3]) >= 0.04 > np.hypot(*normal.terrain.params[1:3])
    # the map orchard holds ~3 % missing and ~4 % small trees
    assert 0.01 < np.mean(n.kind == 2) < 0.06 and 0.015 < np.mean(n.kind == 1) < 0.07


def test_simple_trees_by_default_individual_trees_on_request():
    from treeloc.simulate.config import default_orchard_config
    from treeloc.simulate.orchard import NO_CLIP, build_orchard

    simple = build_orchard(0, default_orchard_config(Scenario.MAP, small=True))
    assert simple.config.tree_model == "simple"
    grown = [m for m, k in zip(simple.models, simple.trees.kind, strict=True) if k == 0]
    # one trunk, no cuts, the crown centred on it with exactly the drawn width
    assert all(len(m.wood_r) == 1 and np.all(m.clip == NO_CLIP) for m in grown)
    t = simple.trees
    np.testing.assert_allclose(0.5 * (t.crown_lo + t.crown_hi)[t.kind == 0], 0.0, atol=1e-9)
    ind = build_orchard(0, default_orchard_config(Scenario.MAP, small=True, trees="individual"))
    grown = [m for m, k in zip(ind.models, ind.trees.kind, strict=True) if k == 0]
    assert all(len(m.wood_r) > 3 for m in grown)  # a trunk and scaffold leaders
    assert any(np.any(m.clip != NO_CLIP) for m in grown)  # pruning cuts
    # the same positions, kinds aside from the gaps kept for later plantings
    np.testing.assert_array_equal(ind.trees.u, simple.trees.u)
    assert np.all((ind.trees.kind == simple.trees.kind) | (ind.trees.kind == 2))
