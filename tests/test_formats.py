"""Every survey form maps to the same trees: one small simulated survey written as LAZ, PLY, PCD,
ROS 2 bags (mcap, sqlite3) and a ROS 1 bag, read back and mapped.

A bag's trajectory is the body's (``base_link``, the odometry's child frame), not the sensor's
as in the simulator's LAZ folder; the pipeline's row coordinates and 0.2 m slice grid follow the
trajectory, so the LAZ a bag is compared with holds the same simulated points and the body's
trajectory, computed here from the sensor's poses and the mounting (scipy, not the bag code).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from treeloc.cli import app
from treeloc.io.las import write_points
from treeloc.io.survey import load_survey
from treeloc.io.trajectory import write_trajectory
from treeloc.pipeline import map_survey
from treeloc.simulate import Scenario, simulate, write_survey
from treeloc.simulate.rosbag import MOUNT_XYZ
from treeloc.survey import Trajectory

runner = CliRunner()
FORMS = {
    "laz": ("laz", "mcap"),
    "ply": ("ply", "mcap"),
    "pcd": ("pcd", "mcap"),
    "mcap": ("rosbag2", "mcap"),
    "sqlite3": ("rosbag2", "sqlite3"),
    "ros1": ("rosbag1", "mcap"),
}


@pytest.fixture(scope="module")
def surveys(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("formats")
    sim = simulate(Scenario.MAP, orchard_seed=3, seed=0, small=True, rate_hz=10.0)
    out = {
        name: write_survey(root / name, sim, format=fmt, bag_storage=storage)
        for name, (fmt, storage) in FORMS.items()
    }
    s = sim.survey
    rot = Rotation.from_euler("ZYX", s.trajectory.rpy[:, ::-1])
    body = Trajectory(s.trajectory.time, s.trajectory.xyz - rot.apply(MOUNT_XYZ), s.trajectory.rpy)
    (root / "laz_body").mkdir()
    write_points(root / "laz_body" / "points.laz", s.xyz, s.gps_time, s.origin)
    write_trajectory(root / "laz_body" / "trajectory.csv", body, s.origin)
    out["laz_body"] = root / "laz_body"
    return out


_TREES: dict[Path, np.ndarray] = {}


def _trees(path: Path) -> np.ndarray:
    """(n, 2) absolute trunk positions of the mapped survey (memoised per test session)."""
    if path not in _TREES:
        s = load_survey(path)
        t = map_survey(s).trees
        _TREES[path] = np.column_stack([t.x + s.origin[0], t.y + s.origin[1]])
    return _TREES[path]


def _same_trees(a: np.ndarray, b: np.ndarray) -> float:
    """Largest distance between matched trunks; fails unless the counts agree."""
    assert len(a) == len(b) and len(a) > 20
    d = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=2)
    i = d.argmin(axis=1)
    assert len(set(i.tolist())) == len(a)  # one-to-one
    return float(d[np.arange(len(a)), i].max())


@pytest.mark.parametrize("form", ["ply", "pcd"])
def test_point_files_map_to_the_laz_trees(surveys: dict[str, Path], form: str) -> None:
    assert _same_trees(_trees(surveys[form]), _trees(surveys["laz"])) < 0.02


@pytest.mark.parametrize("form", ["mcap", "sqlite3", "ros1"])
def test_bags_map_to_the_laz_trees(surveys: dict[str, Path], form: str) -> None:
    bag, laz = load_survey(surveys[form]), load_survey(surveys["laz_body"])
    # the same returns: no return lost, each within the sweep's motion (< 7 mm at 2 m/s)
    assert len(bag) == len(laz) and bag.sensor_side == 1
    assert np.abs(bag.gps_time - laz.gps_time).max() < 1e-6
    assert np.linalg.norm(bag.xyz + bag.origin - laz.xyz - laz.origin, axis=1).max() < 0.01
    assert np.abs(bag.trajectory.xyz + bag.origin - laz.trajectory.xyz - laz.origin).max() < 1e-6
    assert _same_trees(_trees(surveys[form]), _trees(surveys["laz_body"])) < 0.02


def test_bag_trees_as_good_as_laz_against_truth(surveys: dict[str, Path]) -> None:
    import csv

    with (surveys["laz"] / "truth" / "trees.csv").open() as fh:
        truth = np.array(
            [[float(r["x"]), float(r["y"])] for r in csv.DictReader(fh) if r["kind"] != "missing"]
        )

    def error(xy: np.ndarray) -> np.ndarray:
        return np.linalg.norm(xy[:, None, :] - truth[None, :, :], axis=2).min(axis=1)

    laz, bag = _trees(surveys["laz"]), _trees(surveys["mcap"])
    assert len(bag) == len(laz)
    # the body's trajectory moves the pipeline's slice grid: a borderline tree may go either way
    assert abs(int(np.sum(error(bag) < 1.2)) - int(np.sum(error(laz) < 1.2))) <= 1
    assert abs(np.median(error(bag)) - np.median(error(laz))) < 0.05


def test_cli_maps_a_bag_and_converts_it(surveys: dict[str, Path], tmp_path: Path) -> None:
    bag = surveys["ros1"]
    res = runner.invoke(app, ["info", str(bag)])
    assert res.exit_code == 0, res.output
    for needle in (
        "ROS 1 bag",
        "/scan",
        "/odom",
        "base_link -> laser",
        "sensor side: right",
        "points placed",
    ):
        assert needle in res.output
    res = runner.invoke(app, ["convert", str(bag), "-o", str(tmp_path / "conv")])
    assert res.exit_code == 0, res.output
    assert sorted(p.name for p in (tmp_path / "conv").iterdir()) == ["points.laz", "trajectory.csv"]
    assert _same_trees(_trees(tmp_path / "conv"), _trees(bag)) < 0.02
    res = runner.invoke(app, ["convert", str(bag), "-o", str(tmp_path / "conv")])
    assert res.exit_code == 2 and "already exists" in res.output
    res = runner.invoke(app, ["map", str(bag), "-o", str(tmp_path / "m.gpkg"), "--quiet"])
    assert res.exit_code == 0, res.output
    from treeloc.io.mapfile import read_map

    m = read_map(tmp_path / "m.gpkg")
    assert m.n_trees == len(_trees(bag)) and m.provenance["sensor_side"] == 1
    assert any(
        p["path"].endswith(".bag") and len(p["sha256"]) == 64 for p in m.provenance["inputs"]
    )


def test_convert_writes_both_files_or_none(
    surveys: dict[str, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import treeloc.io.trajectory as trajectory

    def broken(*args: object, **kwargs: object) -> None:
        raise OSError("disk full")

    monkeypatch.setattr(trajectory, "write_trajectory", broken)
    with pytest.raises(OSError):
        from treeloc.io.convert import convert_survey
        from treeloc.io.survey import SurveySource

        convert_survey(SurveySource(surveys["pcd"]), tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_bag_options_refused_for_files(surveys: dict[str, Path]) -> None:
    res = runner.invoke(app, ["info", str(surveys["laz"]), "--scan-topic", "/scan"])
    assert res.exit_code == 2 and "apply to ROS bags only" in res.output
    res = runner.invoke(app, ["info", str(surveys["mcap"]), "--extrinsic", "1,2,3"])
    assert (
        res.exit_code == 2
        and "--extrinsic" in res.output
        and len(res.output.strip().splitlines()) == 1
    )
