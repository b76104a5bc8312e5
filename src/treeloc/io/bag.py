"""ROS 1 and ROS 2 bags as surveys (CONTRACT: vehicle logs), read with ``rosbags``.

A bag holds scans (``sensor_msgs/msg/LaserScan`` or ``sensor_msgs/msg/PointCloud2``), poses
(``nav_msgs/msg/Odometry``, or ``/tf`` transforms ``odom -> base_link``, chains allowed) and the
scanner's mounting (``/tf_static`` from the odometry's child frame to the scan's
``header.frame_id``, chains allowed, or ``extrinsic``). Every return is placed in the odometry
frame at its own time:

* LaserScan beam ``i``: time ``header.stamp + i * time_increment``, angle
  ``angle_min + i * angle_increment``; ``inf``, NaN and ranges outside
  ``[range_min, range_max]`` are no return.
* PointCloud2: fields ``x, y, z`` and optionally a per-point time (``t``, ``time`` or
  ``timestamp``): integer values are nanoseconds, values below 1e6 s are offsets from
  ``header.stamp``, others absolute; without one every point has the ``header.stamp``.
* The body's pose at that time is interpolated between odometry poses (position linearly,
  orientation by slerp), so the vehicle's motion during a sweep is compensated. Returns whose
  time lies outside the span of the poses are dropped (they cannot be placed); a bag none of
  whose returns can be placed is bad input.

Scans are streamed: raw messages (:mod:`treeloc.io.bagstream`) are gathered in batches of a
few thousand, decoded together (:mod:`treeloc.io.rosmsg`: LaserScan and Odometry straight from
their serialised layout, PointCloud2 with ``rosbags``' deserialiser), and their returns placed
chunk by chunk by the numba kernels of :mod:`treeloc.io.placement`; no message object is kept,
so memory is bounded by the output points, never by the bag's size.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from treeloc.errors import InputError
from treeloc.io.bagstream import messages
from treeloc.survey import Trajectory

LASER_SCAN = "sensor_msgs/msg/LaserScan"
POINT_CLOUD2 = "sensor_msgs/msg/PointCloud2"
ODOMETRY = "nav_msgs/msg/Odometry"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
SCAN_TYPES = (LASER_SCAN, POINT_CLOUD2)
#: default frames of ``/tf`` odometry (REP 105)
ODOM_FRAME = "odom"
BODY_FRAME = "base_link"
#: names of a PointCloud2's per-point time field, in order of preference
CLOUD_TIME_FIELDS = ("t", "time", "timestamp")
#: time values below this (s) are offsets from ``header.stamp``
OFFSET_LIMIT_S = 1e6
#: returns gathered before a chunk is placed (bounds the working memory of the reader)
CHUNK_RETURNS = 1 << 18
#: PointCloud2 bags: the sensor side is the median of this many placed chunks' lateral medians
SIDE_VOTES = 64
#: a transform on ``/tf`` that moves less than this (m, rad) over the bag counts as static
STATIC_TOLERANCE = 1e-6
#: PointField datatypes (sensor_msgs/msg/PointField)
_POINTFIELD_DTYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
_INTEGER_DATATYPES = {1, 2, 3, 4, 5, 6}


class PoseSource(StrEnum):
    """Where a bag's poses come from."""

    ODOMETRY = "nav_msgs/Odometry"
    TF = "/tf"


def is_ros2_bag(path: Path) -> bool:
    """A ROS 2 bag: a folder with ``metadata.yaml``."""
    return path.is_dir() and (path / "metadata.yaml").is_file()


def is_ros1_bag(path: Path) -> bool:
    """A ROS 1 bag: a ``.bag`` file."""
    return path.is_file() and path.suffix.lower() == ".bag"


def bag_files(path: Path) -> list[Path]:
    """The files that make a bag (for checksums): the ``.bag``, or ``metadata.yaml`` and the
    storage files it lists."""
    if path.is_file():
        return [path]
    files = [path / "metadata.yaml"]
    files += sorted(
        p for p in path.iterdir() if p.is_file() and p.suffix in (".db3", ".mcap", ".zstd")
    )
    return files


# --------------------------------------------------------------------------- rigid transforms


@dataclass(frozen=True)
class Rigid:
    """A rigid transform ``p_parent = rot @ p_child + trans`` (rot: scipy Rotation, trans (3,))."""

    rot: Any
    trans: NDArray[np.float64]

    @staticmethod
    def identity() -> Rigid:
        from scipy.spatial.transform import Rotation

        return Rigid(Rotation.identity(), np.zeros(3))

    @staticmethod
    def from_xyz_rpy(values: tuple[float, ...] | list[float]) -> Rigid:
        """From ``x, y, z, roll, pitch, yaw`` (m, rad), ``R = Rz(yaw) Ry(pitch) Rx(roll)``."""
        from scipy.spatial.transform import Rotation

        x, y, z, roll, pitch, yaw = (float(v) for v in values)
        return Rigid(Rotation.from_euler("ZYX", [yaw, pitch, roll]), np.array([x, y, z]))

    @staticmethod
    def from_quat(trans: NDArray[np.float64], quat: NDArray[np.float64]) -> Rigid:
        from scipy.spatial.transform import Rotation

        return Rigid(Rotation.from_quat(quat), np.asarray(trans, dtype=np.float64))

    def __mul__(self, other: Rigid) -> Rigid:
        return Rigid(self.rot * other.rot, self.rot.apply(other.trans) + self.trans)

    def inv(self) -> Rigid:
        r = self.rot.inv()
        return Rigid(r, -r.apply(self.trans))

    def xyz_rpy(self) -> tuple[float, ...]:
        ypr = self.rot.as_euler("ZYX")
        return (*(float(v) for v in self.trans), float(ypr[2]), float(ypr[1]), float(ypr[0]))


def _chain(
    edges: dict[tuple[str, str], Rigid], src: str, dst: str
) -> tuple[Rigid, list[str]] | None:
    """Pose of frame ``dst`` in frame ``src`` through a chain of ``edges`` (parent, child), each
    edge usable either way; None when no chain joins them."""
    if src == dst:
        return Rigid.identity(), [src]
    nbrs: dict[str, list[tuple[str, Rigid]]] = {}
    for (parent, child), tr in edges.items():
        nbrs.setdefault(parent, []).append((child, tr))
        nbrs.setdefault(child, []).append((parent, tr.inv()))
    seen = {src: (Rigid.identity(), [src])}
    queue = deque([src])
    while queue:
        f = queue.popleft()
        tr_f, path_f = seen[f]
        for g, tr in nbrs.get(f, []):
            if g not in seen:
                seen[g] = (tr_f * tr, [*path_f, g])
                if g == dst:
                    return seen[g]
                queue.append(g)
    return None


def _frame(name: str) -> str:
    return name.lstrip("/")


def _stamp(header: Any, fallback_ns: int) -> float:
    """Header time in seconds; the bag's receive time when the stamp is zero (unset)."""
    sec, nsec = int(header.stamp.sec), int(header.stamp.nanosec)
    if sec == 0 and nsec == 0:
        return fallback_ns * 1e-9
    return sec + nsec * 1e-9


# --------------------------------------------------------------------------- poses


@dataclass(frozen=True)
class PoseTrack:
    """Body poses over time; :meth:`at` interpolates them (position linear, orientation slerp).

    Attributes
    ----------
    time : (M,) float64 s, strictly increasing.
    xyz : (M, 3) float64 m, body origin in the odometry frame.
    quat : (M, 4) float64, body orientation ``qx, qy, qz, qw``.
    """

    time: NDArray[np.float64]
    xyz: NDArray[np.float64]
    quat: NDArray[np.float64]

    @staticmethod
    def build(
        time: NDArray[np.float64], xyz: NDArray[np.float64], quat: NDArray[np.float64]
    ) -> PoseTrack:
        """Sorted by time, duplicates (same time) and non-finite or zero quaternions dropped."""
        time, xyz, quat = (np.asarray(a, dtype=np.float64) for a in (time, xyz, quat))
        norm = np.linalg.norm(quat, axis=1) if len(quat) else np.zeros(0)
        ok = (
            np.isfinite(time)
            & np.isfinite(xyz).all(axis=1)
            & np.isfinite(quat).all(axis=1)
            & (norm > 1e-9)
        )
        time, xyz, quat, norm = time[ok], xyz[ok], quat[ok], norm[ok]
        order = np.argsort(time, kind="stable")
        time, xyz, quat, norm = time[order], xyz[order], quat[order], norm[order]
        if len(time) > 1:
            keep = np.concatenate([time[1:] != time[:-1], [True]])  # the last of equal stamps
            time, xyz, quat, norm = time[keep], xyz[keep], quat[keep], norm[keep]
        return PoseTrack(time, xyz, quat / norm[:, None] if len(norm) else quat)

    def __len__(self) -> int:
        return int(self.time.shape[0])

    def interpolator(self):  # type: ignore[no-untyped-def]
        """A function ``t (n,) -> (xyz (n, 3), quat (n, 4))`` for ``t`` within the track's span.

        Position is linear between the two poses around ``t``; orientation is their slerp,
        ``R_k exp(a log(R_k^-1 R_k+1))`` with ``a`` the fraction of the interval, exactly what
        ``scipy.spatial.transform.Slerp`` computes: scipy gives each interval's rotation vector,
        the per-point quaternion algebra is plain numpy (10^6 points in tens of ms).
        """
        from scipy.spatial.transform import Rotation

        rot = Rotation.from_quat(self.quat)
        step = (rot[:-1].inv() * rot[1:]).as_rotvec()  # (M-1, 3) rad
        # per interval: start position, displacement, start orientation, rotation vector
        table = np.column_stack(
            [self.xyz[:-1], np.diff(self.xyz, axis=0), rot.as_quat()[:-1], step]
        )
        t_ref = self.time
        dt = np.diff(t_ref)

        def at(t: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
            k = np.clip(np.searchsorted(t_ref, t, side="right") - 1, 0, len(t_ref) - 2)
            row = table[k]
            a = ((t - t_ref[k]) / dt[k])[:, None]
            xyz = row[:, 0:3] + a * row[:, 3:6]
            half = (0.5 * a) * row[:, 10:13]
            angle = np.sqrt(np.einsum("ij,ij->i", half, half))[:, None]
            dq = np.concatenate([half * np.sinc(angle / np.pi), np.cos(angle)], axis=1)
            return xyz, quat_multiply(row[:, 6:10], dq)

        return at


def quat_multiply(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    """Hamilton products ``a b`` of (n, 4) quaternions ``x, y, z, w``."""
    ax, ay, az, aw = a[:, 0], a[:, 1], a[:, 2], a[:, 3]
    bx, by, bz, bw = b[:, 0], b[:, 1], b[:, 2], b[:, 3]
    return np.column_stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ]
    )


def _cross(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    ax, ay, az = a[:, 0], a[:, 1], a[:, 2]
    bx, by, bz = b[:, 0], b[:, 1], b[:, 2]
    return np.column_stack([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx])


def quat_rotate(q: NDArray[np.float64], v: NDArray[np.float64]) -> NDArray[np.float64]:
    """Rotate (n, 3) vectors by (n, 4) unit quaternions ``x, y, z, w``."""
    u, w = q[:, :3], q[:, 3:4]
    t = 2.0 * _cross(u, v)
    return v + w * t + _cross(u, t)


def _compose_tracks(parts: list[PoseTrack | Rigid]) -> PoseTrack:
    """Compose a chain of transforms (tracks and constants) at the times of its densest track."""
    from scipy.spatial.transform import Rotation

    tracks = [p for p in parts if isinstance(p, PoseTrack)]
    base = max(tracks, key=len)
    lo = max(float(tr.time[0]) for tr in tracks)
    hi = min(float(tr.time[-1]) for tr in tracks)
    t = base.time[(base.time >= lo) & (base.time <= hi)]
    if t.size < 2:
        return PoseTrack(t, np.zeros((t.size, 3)), np.tile([0.0, 0.0, 0.0, 1.0], (t.size, 1)))
    rot = Rotation.identity(len(t))
    trans = np.zeros((len(t), 3))
    for p in parts:
        if isinstance(p, PoseTrack):
            if len(p) == 1:
                x, q = np.repeat(p.xyz, len(t), axis=0), np.repeat(p.quat, len(t), axis=0)
            else:
                x, q = p.interpolator()(t)
            r = Rotation.from_quat(q)
        else:
            x, r = np.tile(p.trans, (len(t), 1)), p.rot
        trans = rot.apply(x) + trans
        rot = rot * r
    return PoseTrack(t, trans, rot.as_quat())


# --------------------------------------------------------------------------- report


@dataclass
class BagReport:
    """What was found in a bag and how it was read (for ``treeloc info`` and error messages)."""

    path: Path
    storage: str
    topics: list[tuple[str, str, int]] = field(default_factory=list)
    scan_topic: str = ""
    scan_type: str = ""
    pose_source: str = ""
    pose_topic: str = ""
    odom_frame: str = ""
    body_frame: str = ""
    scan_frames: list[str] = field(default_factory=list)
    static_edges: list[tuple[str, str]] = field(default_factory=list)
    mounting: dict[str, tuple[float, ...]] = field(default_factory=dict)
    mounting_source: str = ""
    n_scans: int = 0
    n_poses: int = 0
    scan_span: tuple[float, float] = (np.nan, np.nan)
    pose_span: tuple[float, float] = (np.nan, np.nan)
    n_beams: int = 0
    n_no_return: int = 0
    n_outside_poses: int = 0
    n_points: int = 0
    sensor_side: int = 1
    sensor_side_basis: str = ""

    def lines(self) -> list[str]:
        """Human-readable lines."""
        out = [f"form: {self.storage}", "topics:"]
        for name, typ, n in self.topics:
            mark = (
                " (scans)"
                if name == self.scan_topic
                else " (poses)"
                if name == self.pose_topic
                else ""
            )
            out.append(f"  {name}  {typ}  {n} messages{mark}")
        if self.scan_topic:
            out.append(
                f"scans: {self.scan_topic} ({self.scan_type}), {self.n_scans} messages, "
                f"frame {', '.join(self.scan_frames) or '?'}, "
                f"time {self.scan_span[0]:.3f} .. {self.scan_span[1]:.3f} s"
            )
        if self.pose_source:
            out.append(
                f"poses: {self.pose_source} {self.pose_topic}, {self.odom_frame} -> "
                f"{self.body_frame}, "
                f"{self.n_poses} poses, time {self.pose_span[0]:.3f} .. {self.pose_span[1]:.3f} s"
            )
        if self.static_edges:
            out.append(
                "static transforms: " + ", ".join(f"{a} -> {b}" for a, b in self.static_edges)
            )
        for frame, m in self.mounting.items():
            out.append(
                f"mounting ({self.mounting_source}): {self.body_frame} -> {frame}: "
                f"x {m[0]:.3f} y {m[1]:.3f} z {m[2]:.3f} m, roll {m[3]:.4f} pitch {m[4]:.4f} yaw "
                f"{m[5]:.4f} rad"
            )
        if self.n_beams:
            out.append(
                f"returns: {self.n_points:,} points placed of {self.n_beams:,} "
                f"({self.n_no_return:,} no return, {self.n_outside_poses:,} outside the poses' "
                "time span)"
            )
            side = "right" if self.sensor_side > 0 else "left"
            out.append(f"sensor side: {side} ({self.sensor_side_basis})")
        return out


@dataclass(frozen=True)
class BagSurvey:
    """Points and poses read from a bag, in the odometry frame, relative to ``origin``.

    Attributes
    ----------
    xyz : (N, 3) float64 m. time : (N,) float64 s (header clock), in the order read.
    trajectory : the body's poses (the odometry's child frame), relative to ``origin``.
    origin : (3,) float64, the first pose's position rounded to the metre.
    sensor_side : +1 the scanner looks to the body's right, -1 left (from the mounting).
    report : what was found.
    """

    xyz: NDArray[np.float64]
    time: NDArray[np.float64]
    trajectory: Trajectory
    origin: NDArray[np.float64]
    sensor_side: int
    report: BagReport


# --------------------------------------------------------------------------- reading


def open_bag(path: Path):  # type: ignore[no-untyped-def]
    """An open ``rosbags.highlevel.AnyReader`` of the bag (InputError if it cannot be read).

    Bags embed their message definitions; only one that does not (an old sqlite3 bag) gets the
    ROS 2 Humble definitions, whose store takes a while to build.
    """
    from rosbags.highlevel import AnyReader

    def attempt(default):  # type: ignore[no-untyped-def]
        reader = AnyReader([path], default_typestore=default)
        reader.open()
        return reader

    try:
        try:
            return attempt(None)
        except Exception as exc:  # rosbags raises AnyReaderError without definitions
            if "no type definitions" not in str(exc):
                raise
            from rosbags.typesys import Stores, get_typestore

            return attempt(get_typestore(Stores.ROS2_HUMBLE))
    except Exception as exc:  # rosbags raises its own types, yaml and sqlite errors
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise InputError(path, f"not a readable ROS bag ({msg})") from None


def _storage(path: Path, reader) -> str:  # type: ignore[no-untyped-def]
    if not reader.is2:
        return "ROS 1 bag"
    files = [p.suffix for p in bag_files(path)]
    kind = "mcap" if ".mcap" in files else "sqlite3" if ".db3" in files else "?"
    return f"ROS 2 bag ({kind})"


def _pick_topic(
    path: Path,
    topics: dict[str, Any],
    types: tuple[str, ...],
    chosen: str | None,
    what: str,
    option: str,
) -> str | None:
    have = sorted(name for name, info in topics.items() if info.msgtype in types)
    if chosen is not None:
        if chosen not in topics:
            raise InputError(
                path, f"{option} {chosen}: no such topic (topics: {', '.join(sorted(topics))})"
            )
        if topics[chosen].msgtype not in types:
            raise InputError(
                path, f"{option} {chosen}: a {topics[chosen].msgtype} topic, not {what}"
            )
        return chosen
    if len(have) > 1:
        raise InputError(
            path, f"several {what} topics ({', '.join(have)}): choose one with {option}"
        )
    return have[0] if have else None


def _read_tf(reader, conns) -> dict[tuple[str, str], list[tuple[float, tuple[float, ...]]]]:  # type: ignore[no-untyped-def]
    """Every transform of ``conns``: (parent, child) -> [(time, (tx,ty,tz,qx,qy,qz,qw))]."""
    from treeloc.io.rosmsg import tf_message

    ros1 = not reader.is2
    out: dict[tuple[str, str], list[tuple[float, tuple[float, ...]]]] = {}
    for _con, t_ns, raw in messages(reader, conns):
        for sec, nsec, parent, child, pose in tf_message(raw, ros1):
            t = sec + nsec * 1e-9 if sec or nsec else t_ns * 1e-9
            out.setdefault((_frame(parent), _frame(child)), []).append((t, pose))
    return out


def _track(samples: list[tuple[float, tuple[float, ...]]]) -> PoseTrack:
    t = np.array([s[0] for s in samples], dtype=np.float64)
    v = np.array([s[1] for s in samples], dtype=np.float64).reshape(-1, 7)
    return PoseTrack.build(t, v[:, :3], v[:, 3:])


def _is_constant(track: PoseTrack) -> bool:
    from scipy.spatial.transform import Rotation

    if len(track) < 2:
        return True
    dx = float(np.abs(track.xyz - track.xyz[0]).max())
    r = Rotation.from_quat(track.quat)
    da = float((r[0].inv() * r).magnitude().max())
    return dx < STATIC_TOLERANCE and da < STATIC_TOLERANCE


def _static_edges(
    static: dict[tuple[str, str], list[tuple[float, tuple[float, ...]]]],
) -> dict[tuple[str, str], Rigid]:
    """The last value of each static transform."""
    out = {}
    for key, samples in static.items():
        last = max(samples, key=lambda s: s[0])[1]
        out[key] = Rigid.from_quat(np.array(last[:3]), np.array(last[3:]))
    return out


def _tf_frames(dynamic: dict, static: dict) -> tuple[str, str]:  # type: ignore[type-arg]
    """The odometry and body frames of ``/tf`` poses: ``odom`` and ``base_link`` (REP 105) when
    the transforms name them; otherwise the one moving transform's parent or child."""
    frames = {f for key in [*dynamic, *static] for f in key}
    odom = ODOM_FRAME
    if odom not in frames and len(dynamic) == 1:
        odom = next(iter(dynamic))[0]
    body = BODY_FRAME
    if body not in frames:
        children = [c for (p, c) in dynamic if p == odom]
        if len(children) == 1:
            body = children[0]
    return odom, body


def _tf_pose_track(
    path: Path,
    dynamic: dict,
    static: dict[tuple[str, str], Rigid],
    odom_frame: str,
    body_frame: str,
) -> PoseTrack:  # type: ignore[type-arg]
    """The body's pose in the odometry frame from ``/tf`` (a chain of transforms)."""
    tracks = {k: _track(v) for k, v in dynamic.items()}
    nbrs: dict[str, list[tuple[str, tuple[str, str], bool]]] = {}
    for parent, child in [*tracks, *static]:
        nbrs.setdefault(parent, []).append((child, (parent, child), False))
        nbrs.setdefault(child, []).append((parent, (parent, child), True))
    prev: dict[str, tuple[str, tuple[str, str], bool] | None] = {odom_frame: None}
    queue = deque([odom_frame])
    while queue and body_frame not in prev:
        f = queue.popleft()
        for g, key, inverse in nbrs.get(f, []):
            if g not in prev:
                prev[g] = (f, key, inverse)
                queue.append(g)
    if body_frame not in prev:
        frames = sorted({f for k in tracks for f in k})
        raise InputError(
            path,
            f"no odometry: no nav_msgs/Odometry topic and no /tf transforms from {odom_frame} to "
            f"{body_frame} (frames on /tf: {', '.join(frames) or 'none'}; use --odom-topic)",
        )
    steps: list[tuple[tuple[str, str], bool]] = []
    f = body_frame
    while prev[f] is not None:
        g, key, inverse = prev[f]  # type: ignore[misc]
        steps.append((key, inverse))
        f = g
    steps.reverse()
    parts: list[PoseTrack | Rigid] = []
    for key, inverse in steps:
        if key in tracks:
            tr = tracks[key]
            if inverse:
                from scipy.spatial.transform import Rotation

                r = Rotation.from_quat(tr.quat).inv()
                tr = PoseTrack(tr.time, -r.apply(tr.xyz), r.as_quat())
            parts.append(tr)
        else:
            parts.append(static[key].inv() if inverse else static[key])
    if not any(isinstance(p, PoseTrack) for p in parts):
        raise InputError(
            path, f"no odometry: {odom_frame} -> {body_frame} is only a static transform"
        )
    track = _compose_tracks(parts)
    if len(track) < 2:
        raise InputError(
            path, f"no odometry: fewer than two /tf poses of {body_frame} in {odom_frame}"
        )
    return track


#: messages decoded together (bounds the raw bytes held at once)
BATCH_MESSAGES = 4096


def _read_odometry(reader, conns):  # type: ignore[no-untyped-def]
    from treeloc.io.rosmsg import frame_name, odometry_batch

    ros1 = not reader.is2
    times, poses = [], []
    frames: set[bytes] = set()
    children: set[bytes] = set()
    raws: list[Any] = []
    stamps_ns: list[int] = []

    def decode() -> None:
        t, f, c, p = odometry_batch(raws, stamps_ns, ros1)
        times.append(t)
        poses.append(p)
        frames.update(f)
        children.update(c)
        raws.clear()
        stamps_ns.clear()

    for _con, t_ns, raw in messages(reader, conns):
        raws.append(raw)
        stamps_ns.append(t_ns)
        if len(raws) >= BATCH_MESSAGES:
            decode()
    decode()
    arr = np.concatenate(poses) if poses else np.zeros((0, 7))
    track = PoseTrack.build(np.concatenate(times), arr[:, :3], arr[:, 3:])
    frame = sorted(_frame(frame_name(f)) for f in frames)[0] if frames else ""
    child = sorted(_frame(frame_name(c)) for c in children)[0] if children else ""
    return track, frame or ODOM_FRAME, child or BODY_FRAME


class _Gather:
    """Growing output: placed points appended chunk by chunk, joined once at the end."""

    def __init__(self) -> None:
        self.xyz: list[NDArray[np.float64]] = []
        self.time: list[NDArray[np.float64]] = []

    def add(self, xyz: NDArray[np.float64], t: NDArray[np.float64]) -> None:
        if len(t):
            self.xyz.append(xyz)
            self.time.append(t)

    def result(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        if not self.time:
            return np.zeros((0, 3)), np.zeros(0)
        xyz = np.concatenate(self.xyz)
        self.xyz.clear()
        t = np.concatenate(self.time)
        self.time.clear()
        return xyz, t


@dataclass
class _Placer:
    """Places sensor-frame returns at their times in the odometry frame, one chunk at a time
    (numba kernels of :mod:`treeloc.io.placement`)."""

    track: PoseTrack
    mounting: dict[str, Rigid]
    origin: NDArray[np.float64]
    out: _Gather
    report: BagReport
    side_votes: list[float] = field(default_factory=list)

    def __post_init__(self) -> None:
        from treeloc.io.placement import pose_table

        self.table = pose_table(self.track.time, self.track.xyz, self.track.quat)
        self.matrices: dict[str, tuple[NDArray[np.float64], NDArray[np.float64]]] = {}

    def _mount(self, frame: str) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        if frame not in self.matrices:
            m = self.mounting[frame]
            self.matrices[frame] = (
                np.ascontiguousarray(m.rot.as_matrix()),
                np.asarray(m.trans, dtype=np.float64),
            )
        return self.matrices[frame]

    def points(self, frame: str, local: NDArray[np.float64], t: NDArray[np.float64]) -> None:
        """Place (n, 3) sensor-frame points at times (n,)."""
        from treeloc.io.placement import place_points

        rot, trans = self._mount(frame)
        if len(self.side_votes) < SIDE_VOTES and len(t):
            self.side_votes.append(float(np.median(local @ rot[1] + trans[1])))
        xyz, tt, outside = place_points(
            np.ascontiguousarray(local),
            np.ascontiguousarray(t),
            self.track.time,
            self.table,
            rot,
            trans,
            self.origin,
        )
        self.report.n_outside_poses += int(outside)
        self.out.add(xyz, tt)

    def laser(self, frame: str, groups: list[tuple[Any, ...]]) -> None:
        """Place LaserScans: groups of (stamps (s,), params (s, 7), beams per scan (s,), ranges
        (sum of beams,) float32) as :func:`treeloc.io.rosmsg.laser_scan_batch` gives them."""
        from treeloc.io.placement import place_laser_scans

        rot, trans = self._mount(frame)
        stamps = np.concatenate([g[0] for g in groups])
        params = np.concatenate([g[1] for g in groups])
        start = np.zeros(len(stamps) + 1, dtype=np.int64)
        np.cumsum(np.concatenate([g[2] for g in groups]), out=start[1:])
        ranges = np.concatenate([g[3] for g in groups]).astype(np.float32, copy=False)
        place: Any = place_laser_scans  # a numba dispatcher: its signature is the kernel's
        xyz, tt, no_return, outside = place(
            stamps,
            *(np.ascontiguousarray(params[:, c]) for c in (0, 2, 3, 5, 6)),
            start,
            ranges,
            self.track.time,
            self.table,
            rot,
            trans,
            self.origin,
        )
        self.report.n_beams += int(ranges.size)
        self.report.n_no_return += int(no_return)
        self.report.n_outside_poses += int(outside)
        self.out.add(xyz, tt)


def _cloud_dtype(fields, point_step: int, bigendian: bool) -> tuple[np.dtype, str | None, bool]:  # type: ignore[no-untyped-def]
    """A numpy dtype for a PointCloud2 point: x, y, z and the time field (if any)."""
    by_name = {f.name: f for f in fields}
    missing = [c for c in "xyz" if c not in by_name]
    if missing:
        raise ValueError(
            f"PointCloud2 has no field(s) {', '.join(missing)} (fields: {', '.join(by_name)})"
        )
    tname = next((n for n in CLOUD_TIME_FIELDS if n in by_name), None)
    if tname is None:
        tname = next((n for n in by_name if n.lower() in CLOUD_TIME_FIELDS), None)
    order = ">" if bigendian else "<"
    names, formats, offsets = [], [], []
    for n in ["x", "y", "z"] + ([tname] if tname else []):
        f = by_name[n]
        if f.datatype not in _POINTFIELD_DTYPES:
            raise ValueError(f"PointCloud2 field {n!r} has unknown datatype {f.datatype}")
        names.append(n)
        formats.append(order + _POINTFIELD_DTYPES[f.datatype])
        offsets.append(f.offset)
    dtype = np.dtype(
        {"names": names, "formats": formats, "offsets": offsets, "itemsize": point_step}
    )
    integer = tname is not None and by_name[tname].datatype in _INTEGER_DATATYPES
    return dtype, tname, integer


def _cloud_points(
    msg, cache: dict, stamp: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:  # type: ignore[type-arg, no-untyped-def]
    """(n,3) sensor-frame points and (n,) times (s) of a PointCloud2 (non-finite/zero dropped)."""
    key = (
        tuple((f.name, f.offset, f.datatype) for f in msg.fields),
        msg.point_step,
        msg.is_bigendian,
    )
    if key not in cache:
        cache[key] = _cloud_dtype(msg.fields, msg.point_step, bool(msg.is_bigendian))
    dtype, tname, integer = cache[key]
    data = np.asarray(msg.data, dtype=np.uint8)
    w, h, step = int(msg.width), int(msg.height), int(msg.point_step)
    if h > 1 and int(msg.row_step) != w * step:
        data = (
            data[: h * int(msg.row_step)].reshape(h, int(msg.row_step))[:, : w * step].reshape(-1)
        )
    pts = np.frombuffer(np.ascontiguousarray(data[: w * h * step]), dtype=dtype)
    xyz = np.column_stack([pts["x"], pts["y"], pts["z"]]).astype(np.float64)
    if tname is None:
        t = np.full(len(pts), stamp)
    else:
        t = pts[tname].astype(np.float64)
        if integer:
            t *= 1e-9
        t = np.where(t < OFFSET_LIMIT_S, stamp + t, t)
    return xyz, t


def read_bag(
    path: str | Path,
    scan_topic: str | None = None,
    odom_topic: str | None = None,
    extrinsic: tuple[float, ...] | None = None,
) -> BagSurvey:
    """Read a ROS 1 ``.bag`` or a ROS 2 bag folder as a survey (see the module docstring).

    Parameters
    ----------
    path : the bag.
    scan_topic : the LaserScan/PointCloud2 topic (default: the only one).
    odom_topic : the Odometry topic, or a ``tf2_msgs/TFMessage`` topic (default: the only
        Odometry topic, else ``/tf``).
    extrinsic : the scanner's pose in the body frame, ``x, y, z, roll, pitch, yaw`` (m, rad,
        ``R = Rz Ry Rx``); replaces ``/tf_static``.

    Returns
    -------
    BagSurvey : points and the body's poses in the odometry frame.

    Raises
    ------
    InputError : one line naming the bag: no scans, no poses, no mounting, no overlap in time.
    """
    chunks = iter_bag(path, scan_topic, odom_topic, extrinsic)
    start = next(chunks)
    assert isinstance(start, BagStart)
    out = _Gather()
    for c in chunks:
        assert isinstance(c, BagChunk)
        out.add(c.xyz, c.time)
    xyz, t = out.result()
    r = start.report
    return BagSurvey(xyz, t, start.trajectory, start.origin, r.sensor_side, r)


@dataclass(frozen=True)
class BagStart:
    """What :func:`iter_bag` yields first: the poses, before any scan is read.

    Attributes
    ----------
    trajectory : the body's poses, relative to ``origin``.
    origin : (3,) float64, the first pose's position rounded to the metre.
    report : what was found; complete (``sensor_side`` included) once the iterator is exhausted.
    """

    trajectory: Trajectory
    origin: NDArray[np.float64]
    report: BagReport


@dataclass(frozen=True)
class BagChunk:
    """Placed returns of a few scans, as :func:`iter_bag` yields them after :class:`BagStart`.

    Attributes
    ----------
    xyz : (n, 3) float64 m, relative to the origin. time : (n,) float64 s.
    sensor_side : +1 / -1 once the scans read so far decide it (it never changes after), else
        None; the final side is ``report.sensor_side`` once the iterator is exhausted.
    """

    xyz: NDArray[np.float64]
    time: NDArray[np.float64]
    sensor_side: int | None


def iter_bag(
    path: str | Path,
    scan_topic: str | None = None,
    odom_topic: str | None = None,
    extrinsic: tuple[float, ...] | None = None,
) -> Iterator[BagStart | BagChunk]:
    """Read a bag as :func:`read_bag` does, streaming: one :class:`BagStart` (the poses), then
    a :class:`BagChunk` per placed chunk of returns, in the order read (scans in message order,
    each chunk at most a few :data:`CHUNK_RETURNS`). The bag stays open until the iterator is
    exhausted or closed. Errors as :func:`read_bag` (a bag with no placeable return raises at
    the end)."""
    path = Path(path)
    reader = open_bag(path)
    try:
        yield from _read(path, reader, scan_topic, odom_topic, extrinsic)
    finally:
        reader.close()


def _side(lateral: float) -> int:
    """The sensor side from where the scanner looks in the body frame (+y is left)."""
    return -1 if lateral > 0 else 1


def _read(path: Path, reader, scan_topic, odom_topic, extrinsic) -> Iterator[BagStart | BagChunk]:  # type: ignore[no-untyped-def]
    topics = reader.topics
    report = BagReport(path, _storage(path, reader))
    report.topics = [(n, str(i.msgtype), int(i.msgcount)) for n, i in sorted(topics.items())]

    # --- which topics
    scan = _pick_topic(
        path, topics, SCAN_TYPES, scan_topic, "LaserScan/PointCloud2", "--scan-topic"
    )
    if scan is None or topics[scan].msgcount == 0:
        raise InputError(
            path, "no scans: the bag has no sensor_msgs/LaserScan or PointCloud2 messages"
        )
    report.scan_topic, report.scan_type = scan, str(topics[scan].msgtype)
    tf_topics = [n for n, i in topics.items() if i.msgtype == TF_MESSAGE]
    static_topics = [n for n in tf_topics if n.rstrip("/").endswith("tf_static")]
    dynamic_topics = [n for n in tf_topics if n not in static_topics]
    if odom_topic is not None:
        odom = _pick_topic(
            path,
            topics,
            (ODOMETRY, TF_MESSAGE),
            odom_topic,
            "Odometry or TFMessage",
            "--odom-topic",
        )
    else:
        odom = _pick_topic(path, topics, (ODOMETRY,), None, "nav_msgs/Odometry", "--odom-topic")

    def conns(names: list[str]) -> list[Any]:
        return [c for n in names for c in topics[n].connections]

    # --- the mounting's static transforms
    static_raw = _read_tf(reader, conns(static_topics)) if static_topics else {}
    static = _static_edges(static_raw)
    dynamic: dict | None = None  # type: ignore[type-arg]

    # --- poses
    if odom is not None and topics[odom].msgtype == ODOMETRY:
        track, odom_frame, body_frame = _read_odometry(reader, conns([odom]))
        report.pose_source, report.pose_topic = PoseSource.ODOMETRY.value, odom
    else:
        tf_names = [odom] if odom is not None else dynamic_topics
        if not tf_names:
            raise InputError(path, "no odometry: the bag has no nav_msgs/Odometry topic and no /tf")
        dynamic = _read_tf(reader, conns(tf_names))
        odom_frame, body_frame = _tf_frames(dynamic, static)
        track = _tf_pose_track(path, dynamic, static, odom_frame, body_frame)
        report.pose_source, report.pose_topic = PoseSource.TF.value, tf_names[0]
    report.odom_frame, report.body_frame = odom_frame, body_frame
    report.n_poses = len(track)
    if len(track) < 2:
        raise InputError(path, f"no odometry: {len(track)} usable pose(s) on {report.pose_topic}")
    report.pose_span = (float(track.time[0]), float(track.time[-1]))
    report.static_edges = sorted(static)

    # --- mounting per scan frame (found on the first scan of each frame)
    fixed = Rigid.from_xyz_rpy(extrinsic) if extrinsic is not None else None
    mounting: dict[str, Rigid] = {}

    def mount(frame: str) -> Rigid:
        nonlocal dynamic
        if frame in mounting:
            return mounting[frame]
        if fixed is not None:
            m, source = fixed, "--extrinsic"
        else:
            found = _chain(static, body_frame, frame)
            source = "/tf_static"
            if found is None and dynamic_topics:
                # some drivers publish fixed mountings on /tf: accept the ones that never move
                if dynamic is None:
                    dynamic = _read_tf(reader, conns(dynamic_topics))
                constant = {}
                for key, samples in dynamic.items():
                    tr = _track(samples)
                    if len(tr) and _is_constant(tr):
                        constant[key] = Rigid.from_quat(tr.xyz[-1], tr.quat[-1])
                found = _chain({**constant, **static}, body_frame, frame)
                source = "/tf_static + fixed /tf"
            if found is None:
                have = ", ".join(f"{a} -> {b}" for a, b in sorted(static)) or "none"
                raise InputError(
                    path,
                    f"no mounting: no /tf_static chain from {body_frame} to the scan frame {frame} "
                    f"(static transforms: {have}); give --extrinsic x,y,z,roll,pitch,yaw",
                )
            m = found[0]
            if frame == body_frame:
                source = "scan frame is the body frame"
        mounting[frame] = m
        report.mounting[frame] = m.xyz_rpy()
        report.mounting_source = source
        return m

    # --- stream the scans
    from treeloc.io.trajectory import rpy_from_quaternions

    origin = np.round(track.xyz[0])
    traj = Trajectory(
        time=track.time.copy(), xyz=track.xyz - origin, rpy=rpy_from_quaternions(track.quat)
    )
    yield BagStart(traj, origin, report)
    out = _Gather()
    placer = _Placer(track, mounting, origin, out, report)
    laser = report.scan_type == LASER_SCAN
    pending: dict[str, list[Any]] = {}
    pending_n = 0
    cloud_cache: dict = {}  # type: ignore[type-arg]
    t_first, t_last = np.inf, -np.inf
    side_laser: list[float] = []

    def flush() -> None:
        nonlocal pending_n
        for frame, items in pending.items():
            if laser:
                placer.laser(frame, items)
            else:
                local = np.concatenate([x for x, _ in items])
                t = np.concatenate([tt for _, tt in items])
                placer.points(frame, local, t)
        pending.clear()
        pending_n = 0

    from treeloc.io.rosmsg import laser_scan_batch

    ros1 = not reader.is2
    frame_names: dict[str, str] = {}
    raws: list[Any] = []
    stamps_ns: list[int] = []
    raw_bytes = 0

    def frame_of(frame_id: str) -> str:
        frame = frame_names.get(frame_id)
        if frame is None:
            frame = frame_names[frame_id] = _frame(frame_id)
        mount(frame)
        return frame

    def decode_scans() -> None:
        nonlocal pending_n, raw_bytes, t_first, t_last
        try:
            groups = laser_scan_batch(raws, stamps_ns, ros1)
        except Exception as exc:  # a truncated or foreign message
            raise InputError(path, f"cannot decode a LaserScan message on {scan} ({exc})") from None
        for frame_id, stamps, params, ranges in groups:
            frame = frame_of(frame_id)
            report.n_scans += len(stamps)
            n_beams = (
                np.array([len(r) for r in ranges])
                if isinstance(ranges, list)
                else np.full(len(stamps), ranges.shape[1])
            )
            ends = stamps + np.maximum(n_beams - 1, 0) * params[:, 3]
            t_first = min(t_first, float(stamps.min()), float(ends.min()))
            t_last = max(t_last, float(stamps.max()), float(ends.max()))
            if not side_laser:
                mid = 0.5 * (params[0, 0] + params[0, 1])
                side_laser.append(
                    float(mounting[frame].rot.apply([np.cos(mid), np.sin(mid), 0.0])[1])
                )
            flat = np.concatenate(ranges) if isinstance(ranges, list) else ranges.reshape(-1)
            pending.setdefault(frame, []).append((stamps, params, n_beams, flat))
            pending_n += int(n_beams.sum())
        raws.clear()
        stamps_ns.clear()
        raw_bytes = 0
        if pending_n >= CHUNK_RETURNS:
            flush()

    def decided_side() -> int | None:
        if laser:
            return _side(side_laser[0]) if side_laser else None
        votes = placer.side_votes
        return _side(float(np.median(votes))) if len(votes) >= SIDE_VOTES else None

    def placed() -> BagChunk:
        xyz, t = out.result()
        report.n_points += int(t.size)
        return BagChunk(xyz, t, decided_side())

    for con, t_ns, raw in messages(reader, conns([scan])):
        if out.time:
            yield placed()
        if laser:
            raws.append(raw)
            stamps_ns.append(t_ns)
            raw_bytes += len(raw)
            if len(raws) >= BATCH_MESSAGES or raw_bytes >= 4 * CHUNK_RETURNS:
                decode_scans()
            continue
        try:
            msg = reader.deserialize(raw, con.msgtype)
        except Exception as exc:  # a truncated or foreign message
            raise InputError(
                path, f"cannot decode a {con.msgtype} message on {scan} ({exc})"
            ) from None
        frame = frame_of(msg.header.frame_id)
        stamp = _stamp(msg.header, t_ns)
        report.n_scans += 1
        try:
            local, t = _cloud_points(msg, cloud_cache, stamp)
        except ValueError as exc:
            raise InputError(path, f"{scan}: {exc}") from None
        n_all = local.shape[0]
        keep = np.isfinite(local).all(axis=1) & np.isfinite(t) & (np.abs(local).sum(axis=1) > 0)
        report.n_beams += n_all
        report.n_no_return += int(n_all - keep.sum())
        local, t = local[keep], t[keep]
        if t.size:
            t_first, t_last = min(t_first, float(t.min())), max(t_last, float(t.max()))
        pending.setdefault(frame, []).append((local, t))
        pending_n += local.shape[0]
        if pending_n >= CHUNK_RETURNS:
            flush()
    if raws:
        decode_scans()
    flush()
    if out.time:
        yield placed()
    report.scan_frames = sorted(mounting)
    report.scan_span = (float(t_first), float(t_last))
    if report.n_points == 0:
        if report.n_beams == report.n_no_return:
            raise InputError(path, f"no returns: every beam on {scan} is inf, NaN or out of range")
        raise InputError(
            path,
            f"scan times {t_first:.3f} .. {t_last:.3f} s do not overlap the poses' "
            f"{report.pose_span[0]:.3f} .. {report.pose_span[1]:.3f} s: the scans cannot be placed",
        )

    # --- the sensor's side: where the scanner looks in the body frame
    votes = side_laser if laser else placer.side_votes
    lateral = float(np.median(votes)) if votes else 0.0
    side = _side(lateral)
    report.sensor_side = side
    report.sensor_side_basis = (
        "middle beam of the scan in the body frame"
        if laser
        else "median lateral position of the returns in the body frame"
    ) + (f", y = {lateral:+.2f}" if laser else f", {lateral:+.2f} m")
