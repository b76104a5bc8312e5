"""ROS bags written from scratch with the ``rosbags`` writers (not by our simulator).

Each bag holds a vehicle driving a known path with a scanner mounted through a chain of static
transforms; the expected odometry-frame point of every return is computed here independently
(scipy ``Slerp`` and ``Rotation`` on the analytic poses), and the reader must reproduce it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from scipy.spatial.transform import Rotation, Slerp

from treeloc.errors import InputError
from treeloc.io.bag import PoseTrack, quat_rotate, read_bag
from treeloc.io.rosmsg import laser_scan, odometry, tf_message
from treeloc.io.survey import load_survey

SEED = 7
T0 = 1_700_000_000.0  # a realistic epoch clock: float64 keeps microseconds
ODOM_HZ, SCAN_HZ = 20.0, 10.0
N_BEAMS, TIME_INC = 61, 1e-3  # a slow sweep (60 ms), so motion compensation matters
ANGLE_MIN, ANGLE_INC = -np.pi / 2, np.pi / 60
RANGE_MIN, RANGE_MAX = 0.1, 40.0
# base_link -> mount -> laser: the scan plane vertical, beam angle 0 to the body's right
CHAIN = [
    ("base_link", "mount", (0.3, -0.4, 0.6), (0.0, 0.0, -np.pi / 2)),
    ("mount", "laser", (0.05, 0.0, 0.1), (np.pi / 2, 0.0, 0.0)),
]


def _rot(rpy) -> Rotation:  # type: ignore[no-untyped-def]
    return Rotation.from_euler("ZYX", [rpy[2], rpy[1], rpy[0]])


def _body(t: np.ndarray) -> tuple[np.ndarray, Rotation]:
    """The body's true pose in odom at times t (s after T0)."""
    x = 1.2 * t
    y = 0.3 * np.sin(0.5 * t)
    z = 0.1 + 0.02 * np.sin(1.3 * t)
    yaw = 0.15 * np.sin(0.3 * t) + 0.05 * t
    roll, pitch = 0.02 * np.sin(2.1 * t), 0.015 * np.cos(1.7 * t)
    return np.column_stack([x, y, z]), Rotation.from_euler(
        "ZYX", np.column_stack([yaw, pitch, roll])
    )


def _mount() -> tuple[Rotation, np.ndarray]:
    rot, trans = Rotation.identity(), np.zeros(3)
    for _, _, xyz, rpy in CHAIN:
        trans = trans + rot.apply(xyz)
        rot = rot * _rot(rpy)
    return rot, trans


class _Bag:
    """Writes the same messages to any of the three storages."""

    def __init__(self, path: Path, kind: str, compression: str | None = None) -> None:
        self.kind = kind
        self.ros1 = kind == "ros1"
        self.store = get_typestore(Stores.ROS1_NOETIC if self.ros1 else Stores.ROS2_HUMBLE)
        if "tf2_msgs/msg/TFMessage" not in self.store.types:
            self.store.register(
                get_types_from_msg(
                    "geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"
                )
            )
        self.T = self.store.types
        if self.ros1:
            self.writer = Writer1(path)
            if compression is not None:
                self.writer.set_compression(Writer1.CompressionFormat[compression.upper()])
        else:
            plugin = StoragePlugin.MCAP if kind == "mcap" else StoragePlugin.SQLITE3
            self.writer = Writer2(path, version=9, storage_plugin=plugin)
            if compression is not None:
                mode = {"message": CompressionMode.MESSAGE, "file": CompressionMode.FILE}
                self.writer.set_compression(mode[compression], CompressionFormat.ZSTD)
        self.conns: dict[str, object] = {}
        self.seq = 0

    def __enter__(self) -> _Bag:
        self.writer.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.writer.close()

    def header(self, t: float, frame: str):  # type: ignore[no-untyped-def]
        ns = int(round((T0 + t) * 1e9))
        kw = {
            "stamp": self.T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9),
            "frame_id": frame,
        }
        if self.ros1:
            kw["seq"] = self.seq
            self.seq += 1
        return self.T["std_msgs/msg/Header"](**kw)

    def write(self, topic: str, t: float, msg) -> None:  # type: ignore[no-untyped-def]
        typ = msg.__msgtype__
        if topic not in self.conns:
            self.conns[topic] = self.writer.add_connection(topic, typ, typestore=self.store)
        data = (
            self.store.serialize_ros1(msg, typ) if self.ros1 else self.store.serialize_cdr(msg, typ)
        )
        self.writer.write(self.conns[topic], int(round((T0 + t) * 1e9)), data)

    def transform(self, t: float, parent: str, child: str, xyz, quat):  # type: ignore[no-untyped-def]
        T = self.T
        return T["geometry_msgs/msg/TransformStamped"](
            header=self.header(t, parent),
            child_frame_id=child,
            transform=T["geometry_msgs/msg/Transform"](
                translation=T["geometry_msgs/msg/Vector3"](
                    x=float(xyz[0]), y=float(xyz[1]), z=float(xyz[2])
                ),
                rotation=T["geometry_msgs/msg/Quaternion"](
                    x=float(quat[0]), y=float(quat[1]), z=float(quat[2]), w=float(quat[3])
                ),
            ),
        )

    def tf(self, topic: str, t: float, items) -> None:  # type: ignore[no-untyped-def]
        self.write(
            topic,
            t,
            self.T["tf2_msgs/msg/TFMessage"](transforms=[self.transform(t, *it) for it in items]),
        )

    def odometry(self, t: float, xyz, quat, child: str = "base_link") -> None:  # type: ignore[no-untyped-def]
        T = self.T
        pose = T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](
                x=float(xyz[0]), y=float(xyz[1]), z=float(xyz[2])
            ),
            orientation=T["geometry_msgs/msg/Quaternion"](
                x=float(quat[0]), y=float(quat[1]), z=float(quat[2]), w=float(quat[3])
            ),
        )
        zero = T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
        self.write(
            "/odom",
            t,
            T["nav_msgs/msg/Odometry"](
                header=self.header(t, "odom"),
                child_frame_id=child,
                pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
                twist=T["geometry_msgs/msg/TwistWithCovariance"](
                    twist=T["geometry_msgs/msg/Twist"](linear=zero, angular=zero),
                    covariance=np.zeros(36),
                ),
            ),
        )

    def scan(
        self, t: float, ranges: np.ndarray, frame: str = "laser", topic: str = "/scan"
    ) -> None:
        self.write(
            topic,
            t,
            self.T["sensor_msgs/msg/LaserScan"](
                header=self.header(t, frame),
                angle_min=ANGLE_MIN,
                angle_max=ANGLE_MIN + (len(ranges) - 1) * ANGLE_INC,
                angle_increment=ANGLE_INC,
                time_increment=TIME_INC,
                scan_time=1 / SCAN_HZ,
                range_min=RANGE_MIN,
                range_max=RANGE_MAX,
                ranges=ranges.astype(np.float32),
                intensities=np.zeros(0, np.float32),
            ),
        )

    def cloud(
        self, t: float, pts: np.ndarray, times: np.ndarray, time_field: str, dtype: str
    ) -> None:
        T = self.T
        PF = T["sensor_msgs/msg/PointField"]
        code = {"u4": 6, "f4": 7, "f8": 8}[dtype]
        rec = np.zeros(
            len(pts),
            dtype={
                "names": ["x", "y", "z", "intensity", time_field],
                "formats": ["<f4", "<f4", "<f4", "<f4", "<" + dtype],
                "offsets": [0, 4, 8, 16, 20],
                "itemsize": 32,
            },
        )
        rec["x"], rec["y"], rec["z"], rec[time_field] = pts[:, 0], pts[:, 1], pts[:, 2], times
        fields = [
            PF(name=n, offset=o, datatype=d, count=1)
            for n, o, d in (
                ("x", 0, 7),
                ("y", 4, 7),
                ("z", 8, 7),
                ("intensity", 16, 7),
                (time_field, 20, code),
            )
        ]
        self.write(
            "/points",
            t,
            T["sensor_msgs/msg/PointCloud2"](
                header=self.header(t, "laser"),
                height=1,
                width=len(pts),
                fields=fields,
                is_bigendian=False,
                point_step=32,
                row_step=32 * len(pts),
                data=np.frombuffer(rec.tobytes(), np.uint8),
                is_dense=False,
            ),
        )


def _ranges(rng: np.random.Generator) -> np.ndarray:
    r = rng.uniform(1.0, 20.0, N_BEAMS)
    bad = rng.choice(N_BEAMS, 12, replace=False)
    r[bad[:3]], r[bad[3:6]], r[bad[6:9]], r[bad[9:]] = np.inf, np.nan, 0.05, 55.0
    return r


def _expected(
    stamps: list[float], ranges: list[np.ndarray], odom_t: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Every valid beam's odometry-frame point, from the bag's own poses (as written)."""
    pos, rot = _body(odom_t)
    slerp = Slerp(odom_t, rot)
    m_rot, m_trans = _mount()
    out, times = [], []
    for s, r in zip(stamps, ranges, strict=True):
        i = np.arange(len(r))
        t = s + i * TIME_INC
        r32 = r.astype(np.float32).astype(np.float64)
        ok = (
            np.isfinite(r32)
            & (r32 >= RANGE_MIN)
            & (r32 <= RANGE_MAX)
            & (t >= odom_t[0])
            & (t <= odom_t[-1])
        )
        theta = np.float32(ANGLE_MIN) + i * np.float64(np.float32(ANGLE_INC))
        r32, theta = r32[ok], theta[ok]
        local = np.column_stack([r32 * np.cos(theta), r32 * np.sin(theta), np.zeros(len(r32))])
        body = m_rot.apply(local) + m_trans
        p = np.column_stack([np.interp(t[ok], odom_t, pos[:, k]) for k in range(3)])
        out.append(slerp(t[ok]).apply(body) + p)
        times.append(t[ok])
    return np.concatenate(out), np.concatenate(times) + T0


def _statics(b: _Bag, t: float) -> None:
    b.tf("/tf_static", t, [(p, c, xyz, _rot(rpy).as_quat()) for p, c, xyz, rpy in CHAIN])


def _write_laser_bag(
    path: Path,
    kind: str,
    odom: str = "odometry",
    statics: bool = True,
    scan_shift: float = 0.0,
    compression: str | None = None,
):
    """A LaserScan bag; poses on /odom ('odometry'), /tf chain ('tf'), or none."""
    rng = np.random.default_rng(SEED)
    odom_t = np.arange(0.0, 10.0 + 1e-9, 1 / ODOM_HZ)
    stamps = list(0.35 + scan_shift + np.arange(int(9.5 * SCAN_HZ)) / SCAN_HZ)
    ranges = [_ranges(rng) for _ in stamps]
    pos, rot = _body(odom_t)
    with _Bag(path, kind, compression) as b:
        if statics:
            _statics(b, 0.0)
            if odom == "tf":  # base_footprint -> base_link is static, odom -> base_footprint moves
                b.tf(
                    "/tf_static", 0.0, [("base_footprint", "base_link", (0, 0, 0.1), (0, 0, 0, 1))]
                )
        events = [(t, "o", k) for k, t in enumerate(odom_t)] + [
            (t + 0.06, "s", k) for k, t in enumerate(stamps)
        ]
        for _, what, k in sorted(events):
            if what == "s":
                b.scan(stamps[k], ranges[k])
            elif odom == "odometry":
                b.odometry(odom_t[k], pos[k], rot[k].as_quat())
            elif odom == "tf":
                foot = pos[k] - rot[k].apply([0, 0, 0.1])
                b.tf("/tf", odom_t[k], [("odom", "base_footprint", foot, rot[k].as_quat())])
    return stamps, ranges, odom_t


KINDS = ["mcap", "sqlite3", "ros1"]


def _bag_path(tmp_path: Path, kind: str, name: str = "b") -> Path:
    return tmp_path / (f"{name}.bag" if kind == "ros1" else name)


@pytest.mark.parametrize("kind", KINDS)
def test_laser_scan_bag_from_scratch(tmp_path: Path, kind: str) -> None:
    path = _bag_path(tmp_path, kind)
    stamps, ranges, odom_t = _write_laser_bag(path, kind)
    want, want_t = _expected(stamps, ranges, odom_t)
    b = read_bag(path)
    got = b.xyz + b.origin
    assert b.report.scan_topic == "/scan" and b.report.pose_topic == "/odom"
    assert b.report.n_no_return == 12 * len(stamps)
    assert got.shape == want.shape
    assert np.abs(got - want).max() < 1e-6  # float32 ranges and angles as in the message
    assert np.abs(b.time - want_t).max() < 1e-6
    assert b.sensor_side == 1  # the mounting looks to the body's right
    # the survey's trajectory is the body (odometry child frame)
    pos, rot = _body(odom_t)
    assert np.allclose(b.trajectory.xyz + b.origin, pos, atol=1e-9)
    assert np.allclose(b.trajectory.rpy[:, 2], np.unwrap(rot.as_euler("ZYX")[:, 0]), atol=1e-9)
    m = b.report.mounting["laser"]
    m_rot, m_trans = _mount()
    assert np.allclose(m[:3], m_trans) and np.allclose(_rot(m[3:]).as_matrix(), m_rot.as_matrix())


@pytest.mark.parametrize("kind", KINDS)
def test_tf_chain_poses_equal_odometry(tmp_path: Path, kind: str) -> None:
    """odom -> base_footprint (/tf) -> base_link (/tf_static): the same body poses and points."""
    a, b = _bag_path(tmp_path, kind, "odom"), _bag_path(tmp_path, kind, "tf")
    _write_laser_bag(a, kind, "odometry")
    _write_laser_bag(b, kind, "tf")
    ra, rb = read_bag(a), read_bag(b)
    assert rb.report.pose_source == "/tf"
    assert np.allclose(ra.trajectory.xyz + ra.origin, rb.trajectory.xyz + rb.origin, atol=1e-9)
    assert np.abs((ra.xyz + ra.origin) - (rb.xyz + rb.origin)).max() < 1e-6


def test_left_looking_mounting_and_extrinsic_override(tmp_path: Path) -> None:
    path = tmp_path / "b"
    _write_laser_bag(path, "mcap")
    # the scanner turned about the body's z by pi: it now looks to the left
    m_rot, m_trans = _mount()
    turned = Rotation.from_euler("z", np.pi) * m_rot
    ypr = turned.as_euler("ZYX")
    ext = (*m_trans, ypr[2], ypr[1], ypr[0])
    b = read_bag(path, extrinsic=ext)
    assert b.sensor_side == -1 and b.report.mounting_source == "--extrinsic"
    s = load_survey(path, extrinsic=ext, sensor_side=1)  # --sensor-side overrides the bag
    assert s.sensor_side == 1


@pytest.mark.parametrize("kind", ["mcap", "ros1"])
@pytest.mark.parametrize(("field", "dtype"), [("t", "u4"), ("time", "f4"), ("timestamp", "f8")])
def test_point_cloud2_with_per_point_time(
    tmp_path: Path, kind: str, field: str, dtype: str
) -> None:
    rng = np.random.default_rng(SEED + 1)
    path = _bag_path(tmp_path, kind)
    odom_t = np.arange(0.0, 10.0 + 1e-9, 1 / ODOM_HZ)
    pos, rot = _body(odom_t)
    stamps = 0.5 + np.arange(40) * 0.2
    expect, expect_t = [], []
    m_rot, m_trans = _mount()
    slerp = Slerp(odom_t, rot)
    with _Bag(path, kind) as b:
        _statics(b, 0.0)
        for k, t in enumerate(odom_t):
            b.odometry(t, pos[k], rot[k].as_quat())
        for s in stamps:
            n = 50
            pts = rng.uniform(-10, 10, (n, 3)).astype(np.float32)
            pts[:3] = np.nan  # no returns
            off = np.sort(rng.uniform(0, 0.1, n))
            if dtype == "u4":
                raw = np.round(off * 1e9).astype(np.uint32)  # nanoseconds after the stamp
                t_pt = s + raw * 1e-9
            elif dtype == "f4":
                raw = off.astype(np.float32)  # seconds after the stamp
                t_pt = s + raw.astype(np.float64)
            else:
                raw = T0 + s + off  # absolute seconds
                t_pt = raw - T0
            b.cloud(s, pts, raw, field, dtype)
            ok = np.isfinite(pts).all(axis=1)
            body = m_rot.apply(pts[ok].astype(np.float64)) + m_trans
            p = np.column_stack([np.interp(t_pt[ok], odom_t, pos[:, j]) for j in range(3)])
            expect.append(slerp(t_pt[ok]).apply(body) + p)
            expect_t.append(t_pt[ok])
    got = load_survey(path)
    want = np.concatenate(expect)
    want_t = np.concatenate(expect_t) + T0
    order = np.argsort(want_t, kind="stable")
    assert np.abs(got.gps_time - want_t[order]).max() < 1e-5
    assert np.abs(got.xyz + got.origin - want[order]).max() < 1e-4
    assert np.all(np.diff(got.gps_time) >= 0)


def _bad(tmp_path: Path, what: str) -> Path:
    path = tmp_path / "bad"
    if what == "no odometry":
        _write_laser_bag(path, "mcap", odom="none")
    elif what == "no mounting":
        _write_laser_bag(path, "mcap", statics=False)
    elif what == "no overlap":
        _write_laser_bag(path, "mcap", scan_shift=100.0)
    elif what == "no scans":
        with _Bag(path, "mcap") as b:
            for t in range(5):
                b.odometry(float(t), (t, 0, 0), (0, 0, 0, 1))
    return path


@pytest.mark.parametrize(
    ("what", "needle"),
    [
        ("no odometry", "no odometry"),
        ("no mounting", "no mounting: no /tf_static chain from base_link to the scan frame laser"),
        ("no overlap", "do not overlap"),
        ("no scans", "no scans"),
    ],
)
def test_bag_that_cannot_be_placed_is_one_line(tmp_path: Path, what: str, needle: str) -> None:
    path = _bad(tmp_path, what)
    with pytest.raises(InputError) as info:
        load_survey(path)
    msg = str(info.value)
    assert needle in msg and str(path) in msg and "\n" not in msg


def test_extrinsic_places_a_bag_without_mounting(tmp_path: Path) -> None:
    a, b = tmp_path / "a", _bad(tmp_path, "no mounting")
    _write_laser_bag(a, "mcap")
    m_rot, m_trans = _mount()
    ypr = m_rot.as_euler("ZYX")
    s = load_survey(b, extrinsic=(*m_trans, ypr[2], ypr[1], ypr[0]))
    ref = load_survey(a)
    assert np.abs(s.xyz + s.origin - ref.xyz - ref.origin).max() < 1e-6


def test_several_scan_topics_need_a_choice(tmp_path: Path) -> None:
    path = tmp_path / "b"
    rng = np.random.default_rng(SEED)
    with _Bag(path, "mcap") as b:
        _statics(b, 0.0)
        for k, t in enumerate(np.arange(0, 3, 0.05)):
            pos, rot = _body(np.array([t]))
            b.odometry(t, pos[0], rot[0].as_quat())
            if k % 2:
                b.scan(t, _ranges(rng), topic="/front")
                b.scan(t, _ranges(rng), topic="/side")
    with pytest.raises(InputError, match="several LaserScan/PointCloud2 topics .*--scan-topic"):
        load_survey(path)
    one = load_survey(path, scan_topic="/side")
    assert len(one) > 0
    with pytest.raises(InputError, match="--scan-topic /nope: no such topic"):
        load_survey(path, scan_topic="/nope")


# --------------------------------------------------------------------- decoders and slerp


@pytest.mark.parametrize("ros1", [False, True])
def test_fast_decoders_match_rosbags(ros1: bool) -> None:
    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    if "tf2_msgs/msg/TFMessage" not in store.types:
        store.register(
            get_types_from_msg(
                "geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"
            )
        )

    class Shim(_Bag):
        def __init__(self) -> None:
            self.ros1, self.store, self.T, self.seq = ros1, store, store.types, 0
            self.sent: list[tuple[str, object]] = []

        def write(self, topic: str, t: float, msg) -> None:  # type: ignore[no-untyped-def]
            self.sent.append((topic, msg))

    b = Shim()
    b.odometry(1.25, (1.5, -2.25, 3.0), (0.1, 0.2, 0.3, 0.927), child="a_longer_child_frame")
    b.tf(
        "/tf",
        2.5,
        [
            ("odom", "x", (1, 2, 3), (0, 0, 0, 1)),
            ("map_frame_5", "odom", (4, 5, 6), (0.5, 0.5, 0.5, 0.5)),
        ],
    )
    b.scan(3.75, np.array([1.0, np.inf, 2.5, np.nan]), frame="laser_frame_7")
    for (_, msg), little in [
        (m, le) for m in b.sent for le in ((True, False) if not ros1 else (True,))
    ]:
        typ = msg.__msgtype__
        raw = (
            store.serialize_ros1(msg, typ)
            if ros1
            else store.serialize_cdr(msg, typ, little_endian=little)
        )
        if typ == "nav_msgs/msg/Odometry":
            sec, nsec, frame, child, pose = odometry(raw, ros1)
            p, q = msg.pose.pose.position, msg.pose.pose.orientation
            assert (sec, nsec) == (msg.header.stamp.sec, msg.header.stamp.nanosec)
            assert (
                frame.rstrip(b"\0").decode() == "odom"
                and child.rstrip(b"\0").decode() == "a_longer_child_frame"
            )
            assert pose == (p.x, p.y, p.z, q.x, q.y, q.z, q.w)
        elif typ == "tf2_msgs/msg/TFMessage":
            got = tf_message(raw, ros1)
            assert [(g[2], g[3]) for g in got] == [("odom", "x"), ("map_frame_5", "odom")]
            tr = msg.transforms[1].transform
            assert got[1][4] == (
                tr.translation.x,
                tr.translation.y,
                tr.translation.z,
                tr.rotation.x,
                tr.rotation.y,
                tr.rotation.z,
                tr.rotation.w,
            )
        else:
            sec, nsec, frame, params, ranges = laser_scan(raw, ros1)
            assert frame == "laser_frame_7" and (sec, nsec) == (
                msg.header.stamp.sec,
                msg.header.stamp.nanosec,
            )
            assert np.array_equal(ranges, msg.ranges, equal_nan=True)
            assert params[2] == pytest.approx(ANGLE_INC) and params[6] == pytest.approx(RANGE_MAX)


def test_interpolation_is_scipy_slerp() -> None:
    rng = np.random.default_rng(SEED + 2)
    t = np.cumsum(rng.uniform(0.01, 0.3, 50))
    rot = Rotation.random(50, random_state=SEED)
    xyz = rng.normal(0, 5, (50, 3))
    track = PoseTrack.build(t, xyz, rot.as_quat())
    tq = np.sort(rng.uniform(t[0], t[-1], 2000))
    tq[:2] = t[0], t[-1]
    p, q = track.interpolator()(tq)
    want = Slerp(t, rot)(tq)
    v = rng.normal(0, 1, (2000, 3))
    assert np.abs(quat_rotate(q, v) - want.apply(v)).max() < 1e-12
    assert np.allclose(
        p, np.column_stack([np.interp(tq, t, xyz[:, k]) for k in range(3)]), atol=1e-12
    )


@pytest.mark.parametrize("what", ["no odometry", "no mounting", "no overlap"])
@pytest.mark.parametrize("command", ["map", "info", "convert"])
def test_cli_bad_bag_exits_2_with_one_line(tmp_path: Path, what: str, command: str) -> None:
    from typer.testing import CliRunner

    from treeloc.cli import app

    path = _bad(tmp_path, what)
    args = {
        "map": ["-o", str(tmp_path / "m.gpkg")],
        "convert": ["-o", str(tmp_path / "out")],
        "info": [],
    }[command]
    res = CliRunner().invoke(app, [command, str(path), *args])
    assert res.exit_code == 2
    errors = [line for line in res.output.splitlines() if line.startswith("treeloc: error:")]
    assert len(errors) == 1 and str(path) in errors[0]
    if command != "info":
        assert len(res.output.strip().splitlines()) == 1
    else:
        assert "/scan" in res.output  # what was found is still shown
    assert not (tmp_path / "m.gpkg").exists() and not (tmp_path / "out").exists()


def test_cli_extrinsic_option(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from treeloc.cli import app

    path = _bad(tmp_path, "no mounting")
    m_rot, m_trans = _mount()
    ypr = m_rot.as_euler("ZYX")
    ext = ",".join(repr(float(v)) for v in (*m_trans, ypr[2], ypr[1], ypr[0]))
    res = CliRunner().invoke(app, ["info", str(path), f"--extrinsic={ext}"])
    assert res.exit_code == 0, res.output
    assert "mounting (--extrinsic)" in res.output and "sensor side: right" in res.output
    res = CliRunner().invoke(app, ["info", str(path), "--extrinsic", "1,2,x,4,5,6"])
    assert res.exit_code == 2 and "not six numbers" in res.output


def test_simulate_refuses_an_unknown_format(tmp_path: Path) -> None:
    import subprocess
    import sys

    cmd = [sys.executable, "-m", "treeloc", "simulate", str(tmp_path / "x"), "--format", "las"]
    res = subprocess.run(cmd, capture_output=True, text=True)
    assert res.returncode == 2 and "--format: unknown format 'las'" in res.stderr
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("kind", KINDS)
def test_fast_message_stream_equals_anyreader(tmp_path: Path, kind: str) -> None:
    from treeloc.io.bag import open_bag
    from treeloc.io.bagstream import messages

    path = _bag_path(tmp_path, kind)
    _write_laser_bag(path, kind, "tf")
    reader = open_bag(path)
    try:
        for topic in ("/scan", "/tf", "/tf_static"):
            conns = [c for c in reader.connections if c.topic == topic]
            fast = [(c.topic, t, bytes(raw)) for c, t, raw in messages(reader, conns)]
            ref = [(c.topic, t, bytes(raw)) for c, t, raw in reader.messages(connections=conns)]
            assert fast == ref and len(ref) > 0
    finally:
        reader.close()


@pytest.mark.parametrize("kind", ["mcap", "sqlite3"])
def test_a_lone_ros2_storage_file_reads(tmp_path: Path, kind: str) -> None:
    path = tmp_path / "b"
    _write_laser_bag(path, kind)
    ref = load_survey(path)
    (storage,) = [p for p in path.iterdir() if p.suffix in (".mcap", ".db3")]
    alone = tmp_path / f"alone{storage.suffix}"
    storage.rename(alone)
    s = load_survey(alone)
    assert np.array_equal(s.xyz + s.origin, ref.xyz + ref.origin) and s.sources == (str(alone),)


@pytest.mark.parametrize("ros1", [False, True])
def test_batch_decoders_with_mixed_layouts(ros1: bool) -> None:
    """Frames and beam counts that change within a batch decode as message by message."""
    from treeloc.io.rosmsg import laser_scan_batch, odometry_batch

    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    rng = np.random.default_rng(SEED + 5)

    class Shim(_Bag):
        def __init__(self) -> None:
            self.ros1, self.store, self.T, self.seq = ros1, store, store.types, 0
            self.sent: list[bytes] = []

        def write(self, topic: str, t: float, msg) -> None:  # type: ignore[no-untyped-def]
            typ = msg.__msgtype__
            self.sent.append(
                bytes(store.serialize_ros1(msg, typ) if ros1 else store.serialize_cdr(msg, typ))
            )

    odo, scans = Shim(), Shim()
    for k in range(40):
        child = ["base_link", "base_link", "base_lnk2", "body"][k % 4]  # equal and unequal lengths
        odo.odometry(
            0.1 * k, rng.normal(size=3), Rotation.random(random_state=k).as_quat(), child=child
        )
        frame = ["laser", "laser", "lidar", "laser_2"][k % 4]
        scans.scan(0.1 * k, rng.uniform(1, 5, 61 if k % 3 else 45), frame=frame)
    t_ns = [int(i) for i in range(40)]
    t, frames, children, poses = odometry_batch(odo.sent, t_ns, ros1)
    for i, raw in enumerate(odo.sent):
        sec, nsec, _, child, pose = odometry(raw, ros1)
        assert t[i] == sec + nsec * 1e-9 and np.array_equal(poses[i], pose)
    assert {c.rstrip(b"\0") for c in children} == {b"base_link", b"base_lnk2", b"body"}
    got: dict[float, tuple[str, np.ndarray]] = {}
    for frame, stamps, params, ranges in laser_scan_batch(scans.sent, t_ns, ros1):
        for j, stamp in enumerate(stamps):
            got[float(stamp)] = (frame, np.asarray(ranges[j]))
            assert params[j, 2] == pytest.approx(ANGLE_INC)
    assert len(got) == 40
    for raw in scans.sent:
        sec, nsec, frame, _, ranges = laser_scan(raw, ros1)
        g_frame, g_ranges = got[sec + nsec * 1e-9]
        assert g_frame == frame and np.array_equal(g_ranges, ranges)


@pytest.mark.parametrize(
    ("kind", "compression"),
    [
        ("mcap", "message"),
        ("mcap", "file"),
        ("sqlite3", "message"),
        ("sqlite3", "file"),
        ("ros1", "bz2"),
    ],
)
def test_compressed_bags_read(tmp_path: Path, kind: str, compression: str) -> None:
    plain, packed = _bag_path(tmp_path, kind, "plain"), _bag_path(tmp_path, kind, "packed")
    _write_laser_bag(plain, kind)
    _write_laser_bag(packed, kind, compression=compression)
    a, b = load_survey(plain), load_survey(packed)
    assert np.array_equal(a.xyz + a.origin, b.xyz + b.origin)
    assert np.array_equal(a.gps_time, b.gps_time)


def test_tf_poses_of_other_frame_names(tmp_path: Path) -> None:
    """/tf world -> robot (no odom, no base_link): the one moving transform is the odometry."""
    path = tmp_path / "b"
    odom_t = np.arange(0.0, 5.0 + 1e-9, 1 / ODOM_HZ)
    pos, rot = _body(odom_t)
    rng = np.random.default_rng(SEED)
    with _Bag(path, "mcap") as b:
        b.tf(
            "/tf_static",
            0.0,
            [("robot", "laser", (0.1, -0.3, 0.5), _rot((np.pi / 2, 0.0, -np.pi / 2)).as_quat())],
        )
        for k, t in enumerate(odom_t):
            b.tf("/tf", t, [("world", "robot", pos[k], rot[k].as_quat())])
            if k % 2 and t < 4.5:
                b.scan(t, _ranges(rng))
    r = read_bag(path)
    assert (r.report.odom_frame, r.report.body_frame) == ("world", "robot")
    assert np.allclose(r.trajectory.xyz + r.origin, pos, atol=1e-9) and r.sensor_side == 1
