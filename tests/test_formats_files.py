"""Trajectory forms (Euler/quaternion CSV, TUM), LAS point formats, PLY and PCD point files."""

from __future__ import annotations

from pathlib import Path

import laspy
import numpy as np
import pytest
from plyfile import PlyData, PlyElement
from pypcd4.pypcd4 import Encoding, PointCloud
from scipy.spatial.transform import Rotation

from treeloc.errors import InputError
from treeloc.io.clouds import read_pcd, read_ply, write_pcd, write_ply
from treeloc.io.las import read_points, write_points
from treeloc.io.survey import load_survey
from treeloc.io.trajectory import read_trajectory, write_trajectory, write_tum
from treeloc.survey import Trajectory

ORIGIN = np.array([612345.0, 6123456.0, 80.0])
SEED = 20261212


def _trajectory(n: int = 120) -> Trajectory:
    rng = np.random.default_rng(SEED)
    t = 1.0e5 + np.arange(n) * 0.02
    yaw = np.linspace(-3.0, 3.6, n)  # crosses +-pi: wrapping must not matter
    rpy = np.column_stack([rng.normal(0, 0.02, n), rng.normal(0, 0.02, n), yaw])
    xyz = ORIGIN + rng.normal(0, 20, (n, 3))
    return Trajectory(t, xyz, rpy)


def _same_trajectory(a: Trajectory, b: Trajectory) -> None:
    assert np.array_equal(a.time, b.time)
    assert np.allclose(a.xyz, b.xyz, atol=1e-9, rtol=0)
    d = np.angle(np.exp(1j * (a.rpy - b.rpy)))  # angles equal modulo 2 pi
    assert np.abs(d).max() < 1e-9


def _rows(values: np.ndarray) -> list[str]:
    return [",".join(repr(float(v)) for v in row) for row in values]


def test_euler_csv_round_trip(tmp_path: Path) -> None:
    tr = _trajectory()
    write_trajectory(tmp_path / "e.csv", tr, np.zeros(3))
    _same_trajectory(read_trajectory(tmp_path / "e.csv"), tr)


def test_spreadsheet_csv_with_bom_crlf_and_shuffled_columns(tmp_path: Path) -> None:
    tr = _trajectory()
    cols = {
        "time": tr.time,
        "x": tr.xyz[:, 0],
        "y": tr.xyz[:, 1],
        "z": tr.xyz[:, 2],
        "roll": tr.rpy[:, 0],
        "pitch": tr.rpy[:, 1],
        "yaw": tr.rpy[:, 2],
    }
    order = ["Yaw", "x", "TIME", "pitch", "z", "roll", "y"]
    body = "\r\n".join(
        [",".join(f'"{c}"' for c in order)]
        + _rows(np.column_stack([cols[c.lower()] for c in order]))
    )
    (tmp_path / "s.csv").write_bytes(b"\xef\xbb\xbf" + body.encode() + b"\r\n\r\n")
    _same_trajectory(read_trajectory(tmp_path / "s.csv"), tr)


def test_csv_with_extra_text_columns(tmp_path: Path) -> None:
    """A GNSS/INS export's extra columns (a fix status, a speed) are not the pose's: text there
    is fine; the pose's own columns must still be numbers."""
    tr = _trajectory()
    rows = _rows(np.column_stack([tr.time, tr.xyz, tr.rpy]))
    body = ["fix,time,x,y,z,roll,pitch,yaw,speed"] + [f"RTK fixed,{r},1.5e0" for r in rows]
    (tmp_path / "g.csv").write_text("\n".join(body) + "\n")
    _same_trajectory(read_trajectory(tmp_path / "g.csv"), tr)
    for lines, needle in (
        (body[:2] + ["RTK," + rows[1]], "line 3 has 8 fields; the header has 9"),
        (body[:2] + ["RTK,abc," + rows[1].split(",", 1)[1] + ",2"], "line 3, field 2: 'abc'"),
    ):
        (tmp_path / "b.csv").write_text("\n".join(lines) + "\n")
        with pytest.raises(InputError, match=needle):
            read_trajectory(tmp_path / "b.csv")


def test_csv_with_quoted_numbers(tmp_path: Path) -> None:
    """Some exports quote every field, numbers too."""
    tr = _trajectory()
    rows = _rows(np.column_stack([tr.time, tr.xyz, tr.rpy]))
    quoted = [",".join(f'"{v}"' for v in r.split(",")) for r in rows]
    (tmp_path / "q.csv").write_text("\n".join(['"time","x","y","z","roll","pitch","yaw"', *quoted]))
    _same_trajectory(read_trajectory(tmp_path / "q.csv"), tr)
    bad = quoted[:1] + ['"1.0","2.0","abc","0","0","0","0"']
    (tmp_path / "b.csv").write_text("\n".join(["time,x,y,z,roll,pitch,yaw", *bad]))
    with pytest.raises(InputError, match="line 3, field 3"):
        read_trajectory(tmp_path / "b.csv")


def test_semicolon_csv(tmp_path: Path) -> None:
    tr = _trajectory()
    body = "\n".join(
        ["time;x;y;z;roll;pitch;yaw"]
        + [r.replace(",", ";") for r in _rows(np.column_stack([tr.time, tr.xyz, tr.rpy]))]
    )
    (tmp_path / "s.csv").write_text(body)
    _same_trajectory(read_trajectory(tmp_path / "s.csv"), tr)


def test_quaternion_csv_equals_euler(tmp_path: Path) -> None:
    tr = _trajectory()
    q = Rotation.from_euler("ZYX", tr.rpy[:, ::-1]).as_quat()
    q[::3] *= -1  # q and -q are the same attitude
    data = np.column_stack(
        [q[:, 3], q[:, 0], tr.xyz[:, 1], q[:, 1], tr.xyz[:, 0], q[:, 2], tr.time, tr.xyz[:, 2]]
    )
    (tmp_path / "q.csv").write_text("\n".join(["qw,qx,y,qy,x,qz,time,z"] + _rows(data)) + "\n")
    _same_trajectory(read_trajectory(tmp_path / "q.csv"), tr)


def test_tum_equals_euler(tmp_path: Path) -> None:
    tr = _trajectory()
    write_tum(tmp_path / "t.txt", tr, np.zeros(3))
    text = (tmp_path / "t.txt").read_text()
    assert text.startswith("#") and "," not in text
    _same_trajectory(read_trajectory(tmp_path / "t.txt"), tr)
    # by hand: comments anywhere, tabs and several spaces
    q = Rotation.from_euler("ZYX", tr.rpy[:, ::-1]).as_quat()
    lines = ["# recorded by hand", ""]
    for i in range(len(tr)):
        vals = [tr.time[i], *tr.xyz[i], *q[i]]
        lines.append("  \t".join(repr(float(v)) for v in vals))
        if i == 5:
            lines.append("# a comment in the middle")
    (tmp_path / "hand.tum").write_text("\n".join(lines))
    _same_trajectory(read_trajectory(tmp_path / "hand.tum"), tr)


def test_optional_columns_default_to_zero(tmp_path: Path) -> None:
    (tmp_path / "a.csv").write_text("yaw,time,y,x\n0.5,1.0,2,3\n0.25,2.0,4,5\n")
    tr = read_trajectory(tmp_path / "a.csv")
    assert np.array_equal(tr.xyz, [[3, 2, 0], [5, 4, 0]])
    assert np.array_equal(tr.rpy, [[0, 0, 0.5], [0, 0, 0.25]])
    (tmp_path / "b.csv").write_text(
        "time,x,y,qx,qy,qz,qw\n1,0,0,0,0,0,1\n2,1,0,0,0,0.7071067811865476,0.7071067811865476\n"
    )
    tr = read_trajectory(tmp_path / "b.csv")
    assert np.allclose(tr.rpy[1], [0, 0, np.pi / 2])
    assert np.array_equal(tr.xyz[:, 2], [0, 0])


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("time,x,y,z,roll,pitch\n1,0,0,0,0,0\n2,0,0,0,0,0\n", "missing column(s) yaw"),
        ("time,x,yaw\n1,0,0\n2,0,0\n", "missing column(s) y"),
        ("time,x,y,qx,qy,qz,qw\n1,0,0,0,0,0,0\n2,0,0,0,0,0,1\n", "quaternion of pose 1"),
        ("1 2 3 4 5 6 7\n2 2 3 4 5 6 7\n", "7 numbers per line"),
        ("1 0 0 0 0 0 0 1\n1 0 0 0 0 0 0 1\n", "duplicated time"),
        ("1 0 0 0 0 0 0 1\n2 0 0 0 0 0 0\n", "line 2 has 7 fields; a TUM line has 8"),
        ("time,x,y,yaw\n1,0,0,0\n", "at least two poses"),
        ("time,x,y,yaw\n1,0,0,0\n2,0,abc,0\n", "line 3, field 3: 'abc' is not a number"),
        ("time,x,x,y,yaw\n1,0,0,0,0\n2,0,0,0,0\n", "appear twice"),
        ("# only a comment\n", "is empty"),
    ],
)
def test_bad_trajectory_is_one_line(tmp_path: Path, text: str, needle: str) -> None:
    p = tmp_path / "bad.csv"
    p.write_text(text)
    with pytest.raises(InputError) as info:
        read_trajectory(p)
    assert needle in str(info.value) and str(p) in str(info.value) and "\n" not in str(info.value)


@pytest.mark.parametrize("fmt", [1, 3, 4, 5, 6, 7, 8, 9, 10])
def test_las_formats_with_gps_time_read(tmp_path: Path, fmt: int) -> None:
    rng = np.random.default_rng(fmt)
    xyz = rng.uniform(-50, 50, (300, 3)).round(3)
    t = np.sort(rng.uniform(1e5, 1e5 + 60, 300))
    write_points(tmp_path / "p.laz", xyz, t, ORIGIN, point_format=fmt)
    assert laspy.read(tmp_path / "p.laz").header.point_format.id == fmt
    back, t2, _ = read_points(tmp_path / "p.laz", ORIGIN)
    assert np.allclose(back, xyz, atol=5e-4, rtol=0) and np.array_equal(t2, t)


def test_las_without_gps_time_takes_a_time_extra_dimension(tmp_path: Path) -> None:
    header = laspy.LasHeader(point_format=0, version="1.2")
    header.add_extra_dim(laspy.ExtraBytesParams(name="time", type=np.float64))
    las = laspy.LasData(header)
    las.x, las.y, las.z = np.arange(4.0), np.zeros(4), np.zeros(4)
    las["time"] = np.array([1.0, 2.0, 3.0, 4.5])
    las.write(tmp_path / "p.las")
    _, t, _ = read_points(tmp_path / "p.las", np.zeros(3))
    assert np.array_equal(t, [1.0, 2.0, 3.0, 4.5])


def _cloud(n: int = 500) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(SEED + 1)
    xyz = ORIGIN + rng.uniform(-30, 30, (n, 3))
    return xyz, np.sort(rng.uniform(1e5, 1e5 + 2, n))


@pytest.mark.parametrize("text", [True, False])
@pytest.mark.parametrize("tname", ["gps_time", "time", "timestamp", "t"])
def test_ply_written_by_plyfile_reads(tmp_path: Path, text: bool, tname: str) -> None:
    xyz, t = _cloud()
    v = np.empty(
        len(t), dtype=[("intensity", "u2"), ("z", "f8"), ("x", "f8"), ("y", "f8"), (tname, "f8")]
    )
    v["x"], v["y"], v["z"], v[tname], v["intensity"] = xyz[:, 0], xyz[:, 1], xyz[:, 2], t, 7
    PlyData([PlyElement.describe(v, "vertex")], text=text).write(str(tmp_path / "p.ply"))
    back, t2, _ = read_ply(tmp_path / "p.ply", ORIGIN)
    assert np.allclose(back, xyz - ORIGIN, atol=1e-9 if not text else 1e-6) and np.allclose(
        t2, t, atol=1e-9, rtol=0
    )


def test_ply_by_hand_and_our_writer(tmp_path: Path) -> None:
    (tmp_path / "h.ply").write_text(
        "ply\nformat ascii 1.0\ncomment by hand\nelement vertex 3\nproperty float x\nproperty "
        "float y\n"
        "property float z\nproperty double time\nend_header\n1 2 3 10.5\n4 5 6 10.75\n7 8 9 11\n"
    )
    xyz, t, _ = read_ply(tmp_path / "h.ply")
    assert np.array_equal(xyz, [[1, 2, 3], [4, 5, 6], [7, 8, 9]]) and np.array_equal(
        t, [10.5, 10.75, 11]
    )
    pts, tt = _cloud()
    write_ply(tmp_path / "w.ply", pts - ORIGIN, tt, ORIGIN)
    ply = PlyData.read(str(tmp_path / "w.ply"))
    assert np.array_equal(ply["vertex"]["x"], pts[:, 0] - ORIGIN[0] + ORIGIN[0])
    back, t2, _ = read_ply(tmp_path / "w.ply", ORIGIN)
    assert np.allclose(back, pts - ORIGIN, atol=1e-9) and np.array_equal(t2, tt)


@pytest.mark.parametrize("encoding", [Encoding.BINARY, Encoding.BINARY_COMPRESSED, Encoding.ASCII])
def test_pcd_written_by_pypcd4_reads(tmp_path: Path, encoding: Encoding) -> None:
    xyz, t = _cloud()
    local = xyz - ORIGIN
    cols = [
        local[:, 0].astype(np.float32),
        local[:, 1].astype(np.float32),
        local[:, 2].astype(np.float32),
        np.full(len(t), 3, np.uint16),
        t,
    ]
    pc = PointCloud.from_points(
        cols,
        ("x", "y", "z", "ring", "timestamp"),
        (np.float32, np.float32, np.float32, np.uint16, np.float64),
    )
    pc.save(tmp_path / "p.pcd", encoding=encoding)
    back, t2, _ = read_pcd(tmp_path / "p.pcd")
    assert np.allclose(back, local, atol=1e-5) and np.allclose(t2, t, atol=1e-6, rtol=0)


def test_pcd_by_hand_ascii_with_any_whitespace(tmp_path: Path) -> None:
    (tmp_path / "h.pcd").write_text(
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z t\nSIZE 4 4 4 8\n"
        "TYPE F F F F\nCOUNT 1 1 1 1\nWIDTH 3\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 3\nDATA "
        "ascii\n"
        "1 2 3 10.5\n4\t5  6 10.75 \n7 8 9 11\n"
    )
    xyz, t, _ = read_pcd(tmp_path / "h.pcd")
    assert np.array_equal(xyz, [[1, 2, 3], [4, 5, 6], [7, 8, 9]]) and np.array_equal(
        t, [10.5, 10.75, 11]
    )


@pytest.mark.parametrize("encoding", ["binary", "binary_compressed", "ascii"])
def test_our_pcd_writer_round_trips_through_pypcd4(tmp_path: Path, encoding: str) -> None:
    xyz, t = _cloud()
    write_pcd(tmp_path / "w.pcd", xyz - ORIGIN, t, ORIGIN, encoding=encoding)
    other = PointCloud.from_path(tmp_path / "w.pcd").numpy(("x", "gps_time"))
    assert np.allclose(other[:, 0], xyz[:, 0], atol=1e-6) and np.allclose(
        other[:, 1], t, atol=1e-6, rtol=0
    )
    back, t2, _ = read_pcd(tmp_path / "w.pcd", ORIGIN)
    assert np.allclose(back, xyz - ORIGIN, atol=1e-6) and np.allclose(t2, t, atol=1e-6, rtol=0)


def test_point_file_without_time_is_one_line(tmp_path: Path) -> None:
    v = np.zeros(3, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
    PlyData([PlyElement.describe(v, "vertex")]).write(str(tmp_path / "p.ply"))
    with pytest.raises(InputError, match="no per-point time field"):
        read_ply(tmp_path / "p.ply")
    (tmp_path / "bad.pcd").write_bytes(b"garbage\x00\x01")
    with pytest.raises(InputError, match="not a readable PCD"):
        read_pcd(tmp_path / "bad.pcd")


def _survey_files(folder: Path, n: int = 400) -> tuple[np.ndarray, np.ndarray]:
    folder.mkdir(parents=True, exist_ok=True)
    tr = _trajectory()
    write_trajectory(folder / "trajectory.csv", tr, np.zeros(3))
    rng = np.random.default_rng(SEED + 2)
    xyz = tr.xyz[0] + rng.uniform(-20, 20, (n, 3)).round(3)
    t = np.sort(rng.uniform(tr.time[0], tr.time[-1], n))
    return xyz, t


@pytest.mark.parametrize("suffix", [".laz", ".ply", ".pcd"])
def test_points_with_trajectory_in_every_point_format(tmp_path: Path, suffix: str) -> None:
    xyz, t = _survey_files(tmp_path)
    origin = np.round(xyz.mean(axis=0))
    pts = tmp_path / f"cloud{suffix}"
    {".laz": write_points, ".ply": write_ply, ".pcd": write_pcd}[suffix](
        pts, xyz - origin, t, origin
    )
    s = load_survey(pts, tmp_path / "trajectory.csv")
    assert np.allclose(s.xyz + s.origin, xyz, atol=6e-4, rtol=0) and np.allclose(s.gps_time, t)


def test_points_out_of_time_order_are_sorted(tmp_path: Path) -> None:
    xyz, t = _survey_files(tmp_path)
    perm = np.random.default_rng(SEED + 3).permutation(len(t))
    write_ply(tmp_path / "points.ply", xyz[perm], t[perm])
    s = load_survey(tmp_path)  # a folder with points.ply + trajectory.csv
    assert np.all(np.diff(s.gps_time) >= 0)
    assert np.allclose(s.xyz + s.origin, xyz, atol=1e-9, rtol=0)
