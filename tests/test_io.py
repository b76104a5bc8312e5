"""Input validation: every bad input is one InputError naming the file and the problem."""

from __future__ import annotations

from pathlib import Path

import laspy
import numpy as np
import pytest

from treeloc.errors import InputError
from treeloc.io.las import read_points, write_points
from treeloc.io.survey import load_survey
from treeloc.io.trajectory import COLUMNS

ORIGIN = np.array([612345.0, 6123456.0, 80.0])


def _write_traj(path: Path, rows: np.ndarray, header: str = ",".join(COLUMNS)) -> None:
    np.savetxt(path, rows, delimiter=",", header=header, comments="", fmt="%.17g")


def _good_survey(folder: Path, n: int = 200) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    t = np.linspace(100.0, 110.0, 101)
    traj = np.column_stack(
        [t, ORIGIN[0] + t, ORIGIN[1] + 0 * t, ORIGIN[2] + 0 * t, 0 * t, 0 * t, 0 * t]
    )
    _write_traj(folder / "trajectory.csv", traj)
    rng = np.random.default_rng(0)
    xyz = rng.uniform(0, 10, size=(n, 3))
    write_points(folder / "points.laz", xyz, np.linspace(100.5, 109.5, n), origin=ORIGIN)


def test_good_survey_loads_with_offset_removed(tmp_path: Path) -> None:
    _good_survey(tmp_path / "s")
    s = load_survey(tmp_path / "s")
    assert len(s) == 200
    assert np.all(np.abs(s.xyz) < 1e3)  # relative to the origin, no UTM-sized numbers
    assert np.allclose(s.origin[:2], [ORIGIN[0] + 100, ORIGIN[1]])


@pytest.mark.parametrize(
    ("mutate", "needle"),
    [
        ("missing_column", "missing column(s) yaw"),
        ("not_increasing", "not increasing"),
        ("duplicated", "duplicated time"),
        ("nan", "NaN or inf"),
        ("empty", "is empty"),
        ("outside", "outside the trajectory's span"),
        ("no_gps_time", "has no GPS time"),
        ("no_points", "holds no points"),
        ("not_las", "not a LAS/LAZ file"),
        ("no_folder", "no such file or folder"),
        ("no_trajectory", "no trajectory.csv"),
    ],
)
def test_bad_input_is_one_line_naming_the_file(tmp_path: Path, mutate: str, needle: str) -> None:
    folder = tmp_path / "s"
    _good_survey(folder)
    traj = np.loadtxt(folder / "trajectory.csv", delimiter=",", skiprows=1)
    bad_file = folder / "trajectory.csv"
    if mutate == "missing_column":
        _write_traj(bad_file, traj[:, :6], header="time,x,y,z,roll,pitch")
    elif mutate == "not_increasing":
        traj[50, 0] = traj[40, 0]
        traj[51, 0] = traj[39, 0]
        _write_traj(bad_file, traj[np.r_[0:50, 51:101]])
    elif mutate == "duplicated":
        traj[50, 0] = traj[49, 0]
        _write_traj(bad_file, traj)
    elif mutate == "nan":
        traj[10, 3] = np.nan
        _write_traj(bad_file, traj)
    elif mutate == "empty":
        bad_file.write_text("")
    elif mutate == "outside":
        bad_file = folder / "points.laz"
        write_points(
            bad_file,
            np.arange(15.0).reshape(5, 3),
            np.array([100.5, 101, 102, 103, 200.0]),
            origin=ORIGIN,
        )
    elif mutate == "no_gps_time":
        bad_file = folder / "points.laz"
        las = laspy.LasData(laspy.LasHeader(point_format=0, version="1.2"))
        las.x = np.zeros(3)
        las.y = np.zeros(3)
        las.z = np.zeros(3)
        las.write(bad_file)
    elif mutate == "no_points":
        bad_file = folder / "points.laz"
        write_points(bad_file, np.zeros((0, 3)), np.zeros(0), origin=ORIGIN)
    elif mutate == "not_las":
        bad_file = folder / "points.laz"
        bad_file.write_bytes(b"this is not a point cloud")
    elif mutate == "no_folder":
        folder = tmp_path / "nowhere"
        bad_file = folder
    elif mutate == "no_trajectory":
        (folder / "trajectory.csv").unlink()
        bad_file = folder
    with pytest.raises(InputError) as info:
        load_survey(folder)
    msg = str(info.value)
    assert needle in msg
    assert str(bad_file) in msg
    assert "\n" not in msg


def test_las_round_trip_keeps_millimetres_at_utm(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    xyz = rng.uniform(-300, 300, size=(1000, 3)).round(3)
    t = np.sort(rng.uniform(0, 1e5, 1000))
    write_points(tmp_path / "p.las", xyz, t, origin=ORIGIN + 0.4)
    back, t2, origin = read_points(tmp_path / "p.las", origin=ORIGIN + 0.4)
    assert np.allclose(back, xyz, atol=5e-4, rtol=0)
    assert np.array_equal(t2, t)
    absolute, _, _ = read_points(tmp_path / "p.las", origin=np.zeros(3))
    assert np.allclose(absolute - (ORIGIN + 0.4), xyz, atol=5e-4, rtol=0)
