"""Field driving end to end on simulated surveys: a stop, then back along the same side in
reverse gear; a stop in the middle of a row; the LiDAR on the vehicle's left.

Truth is compared in the orchard frame (``truth/frame.json``), so the odometry drift of a query
survey does not decide which truth tree a detection is.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree
from typer.testing import CliRunner

from treeloc.cli import app
from treeloc.experiments.truth import read_truth_csv, side_key
from treeloc.simulate import OrchardConfig, Scenario, simulate, write_survey
from treeloc.simulate.frames import FrameTransform

runner = CliRunner()
# A small orchard whose rows are long enough for the two sides of a line to be told apart
# without the gear: on very short rows one side read forwards and the other side read backwards
# are near twins, and with the direction unknown the localiser cannot choose between them.
# Scan rate: at the --small default (6 Hz) the segmentation itself degrades.
ORCHARD = OrchardConfig(n_lines=4, n_positions=20)
ORCHARD_SEED = 4
RATE_HZ = 10.0
#: a detection is of the truth tree whose trunk is nearest, within this: less than half a tree
#: spacing, and tolerant of the trunk estimate where the lowest canopy hides the trunk (the
#: trunk estimate is not what these tests are about)
TRUTH_RADIUS_M = 2.5


def _truth(
    folder: Path, x: np.ndarray, y: np.ndarray, t: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(truth tree id or -1, side key, truth pass) of detections at absolute (x, y), time t."""
    frame = FrameTransform.from_json((folder / "truth" / "frame.json").read_text())
    trees = read_truth_csv(folder / "truth" / "trees.csv")
    passes = read_truth_csv(folder / "truth" / "passes.csv")
    o = frame.to_orchard(np.column_stack([x, y, np.zeros_like(x)]), t)
    present = trees["kind"] != "missing"
    ok = np.isfinite(o[:, :2]).all(axis=1)
    dist = np.full(x.shape[0], np.inf)
    k = np.zeros(x.shape[0], dtype=np.int64)
    tree_xy = np.column_stack([trees["orchard_x"][present], trees["orchard_y"][present]])
    dist[ok], k[ok] = cKDTree(tree_xy).query(o[ok, :2])
    tid = np.where(dist <= TRUTH_RADIUS_M, trees["tree_id"][present][k].astype(np.int64), -1)
    p = np.searchsorted(passes["t_start"], t, side="right") - 1
    side = side_key(passes["line"], passes["side"])[np.clip(p, 0, None)]
    return tid, side, p


def _matches(path: Path) -> dict[str, np.ndarray]:
    with path.open() as fh:
        reader = csv.DictReader(fh)
        rows = list(reader)
    return {k: np.array([float(r[k]) for r in rows]) for k in reader.fieldnames or []}


def _map_trees(gpkg: Path, tmp: Path) -> dict[str, np.ndarray]:
    """The map's trees through ``treeloc export`` (TREES.csv), each stamped with the middle time
    of its row pass (ROWS.csv): a time inside the pass that saw it."""
    trees_csv, rows_csv = tmp / f"{gpkg.stem}-trees.csv", tmp / f"{gpkg.stem}-rows.csv"
    res = runner.invoke(
        app,
        ["export", str(gpkg), "--trees", str(trees_csv), "--rows", str(rows_csv), "--overwrite"],
    )
    assert res.exit_code == 0, res.output
    trees, rows = _matches(trees_csv), _matches(rows_csv)
    mid = dict(zip(rows["row_id"], 0.5 * (rows["t_start"] + rows["t_end"]), strict=True))
    trees["time"] = np.array([mid[r] for r in trees["row_id"]])
    return trees


def _coverage(folder: Path, tid: np.ndarray, p: np.ndarray) -> float:
    """Share of the trees each truth pass passed (not missing) that a detection of it found."""
    obs = read_truth_csv(folder / "truth" / "observations.csv")
    want = {
        (int(a), int(b))
        for a, b, k in zip(obs["pass_id"], obs["tree_id"], obs["kind"], strict=True)
        if k != "missing"
    }
    seen = {(int(a), int(b)) for a, b in zip(p, tid, strict=True) if b >= 0}
    return len(seen & want) / len(want)


@pytest.fixture(scope="module")
def surveys(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("field")
    out = {"root": root}
    for name, scenario, seed in (
        ("map", Scenario.MAP, 0),
        ("stopreverse", Scenario.STOPREVERSE, 2),
    ):
        sim = simulate(
            scenario,
            orchard_seed=ORCHARD_SEED,
            seed=seed,
            small=True,
            rate_hz=RATE_HZ,
            orchard_config=ORCHARD,
        )
        out[name] = write_survey(root / name, sim)
    res = runner.invoke(app, ["map", str(out["map"]), "-o", str(root / "map.gpkg"), "--quiet"])
    assert res.exit_code == 0, res.output
    out["gpkg"] = root / "map.gpkg"
    return out


def test_stopreverse_truth_and_row_passes() -> None:
    from treeloc.config import TreelocConfig
    from treeloc.rows import find_row_passes

    sim = simulate(Scenario.STOPREVERSE, orchard_seed=1, seed=5, small=True)
    p = sim.truth.passes
    assert list(p["gear"]) == ["forward", "forward", "reverse"]
    assert (
        p["line"][1] == p["line"][2]
        and p["side"][1] == p["side"][2]
        and p["line"][0] == p["line"][1]
    )
    assert list(p["direction"][1:]) == ["increasing", "decreasing"]
    assert p["t_start"][2] - p["t_end"][1] == pytest.approx(2.0, abs=1e-6)
    # the vehicle stands still for the 2 s (site frame, no odometry drift) and keeps its heading
    scans = (sim.truth.scan_time > p["t_end"][1] + 0.1) & (
        sim.truth.scan_time < p["t_start"][2] - 0.2
    )
    assert scans.sum() >= 5
    assert np.ptp(sim.truth.scan_site_xyz[scans, :2], axis=0).max() < 1e-9
    tj = sim.survey.trajectory
    assert np.abs(np.diff(np.unwrap(tj.yaw))).max() < 0.05
    # today's pass finder sees the three passes, in the right gears, where the truth has them
    rows = find_row_passes(tj, TreelocConfig().rows)
    assert [r.gear for r in rows] == [1, 1, -1]
    np.testing.assert_allclose([r.t_start for r in rows], p["t_start"], atol=3.0)
    np.testing.assert_allclose([r.t_end for r in rows], p["t_end"], atol=3.0)


@pytest.mark.parametrize("direction", ["known", "unknown"])
def test_stopreverse_survey_covered_and_localised(
    surveys: dict[str, Path], direction: str, tmp_path: Path
) -> None:
    out = tmp_path / "m.csv"
    res = runner.invoke(
        app,
        [
            "localise",
            str(surveys["stopreverse"]),
            "-m",
            str(surveys["gpkg"]),
            "-o",
            str(out),
            "--direction",
            direction,
            "--quiet",
        ],
    )
    assert res.exit_code == 0, res.output
    q = _matches(out)
    assert len(np.unique(q["pass_id"])) == 3
    qtid, qside, qpass = _truth(surveys["stopreverse"], q["x"], q["y"], q["time"])
    assert _coverage(surveys["stopreverse"], qtid, qpass) >= 0.97
    m = _map_trees(surveys["gpkg"], tmp_path)
    mtid, mside, _ = _truth(surveys["map"], m["x"], m["y"], m["time"])
    row_of = {int(k): i for i, k in enumerate(m["tree_id"])}  # MATCHES tree_id -> TREES row
    best = np.array([row_of[int(k)] for k in q["tree_id"]], dtype=np.int64)
    valid = qtid >= 0
    correct = (qtid == mtid[best]) & (qside == mside[best])
    assert valid.sum() >= 0.97 * len(valid)
    assert correct[valid].mean() >= 0.99, (direction, correct[valid].mean())


def test_a_stop_at_a_trunk_mid_row_makes_no_tree(tmp_path: Path) -> None:
    from dataclasses import replace

    from treeloc.pipeline import map_survey
    from treeloc.simulate.config import VehicleConfig
    from treeloc.simulate.scenarios import plan_passes

    base = simulate(Scenario.REPEAT, orchard_seed=2, seed=1, small=True, rate_hz=15.0)
    (straight, *_) = plan_passes(Scenario.REPEAT, base.truth.orchard, VehicleConfig().headland_m)
    tr = base.truth.orchard.trees
    on_line = np.flatnonzero((tr.line == straight.line) & (tr.kind == 0))
    u_stop = float(tr.u[on_line[len(on_line) // 2]])  # stand right at a trunk
    stopping = [replace(straight, u_to=u_stop), replace(straight, u_from=u_stop, stop_s=4.0)]
    found = {}
    for name, plans in (("straight", [straight]), ("stopping", stopping)):
        sim = simulate(
            Scenario.REPEAT, orchard_seed=2, seed=1, small=True, rate_hz=15.0, plans=plans
        )
        res = map_survey(sim.survey)
        assert len(res.passes) == 1
        found[name] = (sim, res)
    sim, res = found["stopping"]
    (stop,) = res.passes[0].row.stops
    assert stop[1] - stop[0] >= 3.0
    a, b = found["straight"][1].trees, res.trees
    assert len(a) == len(b)
    oa = found["straight"][0].to_orchard_frame(np.column_stack([a.x, a.y]), a.time)
    ob = sim.to_orchard_frame(np.column_stack([b.x, b.y]), b.time)
    assert np.abs(oa - ob)[:, :2].max() < 0.3
    assert np.abs(a.width - b.width).max() <= 0.4
    assert np.abs(a.height - b.height).max() < 0.3


def test_lidar_on_the_left_maps_with_the_same_recall(
    surveys: dict[str, Path], tmp_path: Path
) -> None:
    left = write_survey(
        tmp_path / "left",
        simulate(
            Scenario.MAP,
            orchard_seed=ORCHARD_SEED,
            seed=0,
            small=True,
            rate_hz=RATE_HZ,
            orchard_config=ORCHARD,
            sensor_side=-1,
        ),
    )
    recall = {}
    for name, folder, gpkg, args in (
        ("right", surveys["map"], surveys["gpkg"], []),
        ("left", left, tmp_path / "left.gpkg", ["--sensor-side", "left"]),
    ):
        if name == "left":
            res = runner.invoke(app, ["map", str(folder), "-o", str(gpkg), "--quiet", *args])
            assert res.exit_code == 0, res.output
        t = _map_trees(gpkg, tmp_path)
        tid, _, p = _truth(folder, t["x"], t["y"], t["time"])
        recall[name] = _coverage(folder, tid, p)
    assert recall["left"] >= 0.97 and recall["left"] >= recall["right"] - 0.02, recall
    # the same sides of the same lines, seen from the other end
    pl = read_truth_csv(left / "truth" / "passes.csv")
    pr = read_truth_csv(surveys["map"] / "truth" / "passes.csv")
    assert sorted(zip(pl["line"], pl["side"], strict=True)) == sorted(
        zip(pr["line"], pr["side"], strict=True)
    )
    # mapped as if the LiDAR looked right, the band holds no line of trees (and a map without
    # trees is refused, saying which side to try)
    res = runner.invoke(app, ["map", str(left), "-o", str(tmp_path / "wrong.gpkg"), "--quiet"])
    if res.exit_code == 2:
        assert "--sensor-side left" in res.output and not (tmp_path / "wrong.gpkg").exists()
    else:
        assert res.exit_code == 0, res.output
        n_wrong = len(_map_trees(tmp_path / "wrong.gpkg", tmp_path)["x"])
        assert n_wrong < 0.2 * len(_map_trees(tmp_path / "left.gpkg", tmp_path)["x"])


def test_simulate_cli_sensor_side(tmp_path: Path) -> None:
    from treeloc.errors import TreelocError

    res = runner.invoke(app, ["simulate", str(tmp_path / "o"), "--small", "--sensor-side", "up"])
    assert res.exit_code != 0 and isinstance(res.exception, TreelocError)
    assert str(res.exception).startswith("--sensor-side") and "\n" not in str(res.exception)
    assert not (tmp_path / "o").exists()
