"""A simulated survey as a vehicle log: ROS 1 / ROS 2 bags with LaserScan, Odometry and TF.

The simulator casts each scan's rays from one sensor pose (position ``truth.scan_site_xyz``) and
stamps ray ``j`` of scan ``s`` at ``truth.scan_time[s] + ray_dt[j]``. :func:`laser_scans`
recovers every scan's ranges exactly from that geometry: a point's scan and ray follow from its
time, its range is its distance from the scan's sensor position in the site frame. Beams
without a return are ``+inf`` (REP 117).

The bag holds, on the survey's clock:

* ``/scan`` (``sensor_msgs/msg/LaserScan``, frame ``laser``): one message per sweep,
  ``header.stamp`` = the first beam's time, ``time_increment`` = the mirror's time per beam;
* ``/odom`` (``nav_msgs/msg/Odometry``, ``odom -> base_link``) at the trajectory's rate, and
  the same poses on ``/tf``;
* ``/tf_static``: ``base_link -> laser``, the scanner mounted :data:`MOUNT_XYZ` off the body's
  origin, its scan plane vertical and across the body, beam angle 0 pointing to the body's right.

The odometry frame is the survey's frame; ``base_link`` has the vehicle's attitude and sits
below and behind the sensor, so the survey's trajectory from the bag is the body's, not the
sensor's.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from treeloc.io.atomic import atomic_path
from treeloc.simulate.scenarios import Simulation, ray_directions

#: the scanner's position in ``base_link`` (m): forward, left, up
MOUNT_XYZ = (0.45, -0.55, 0.85)
#: the scanner's axes in ``base_link`` (columns): x to the body's right, y up, z backwards
LASER_AXES = np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
ODOM_FRAME, BODY_FRAME, LASER_FRAME = "odom", "base_link", "laser"
SCAN_TOPIC, ODOM_TOPIC = "/scan", "/odom"


@dataclass(frozen=True)
class LaserScans:
    """Every sweep of a simulated survey as LaserScan fields.

    Attributes
    ----------
    stamp : (S,) float64 s, time of beam 0 of each sweep.
    ranges : (S, J) float32 m, ``inf`` = no return.
    angle_min, angle_increment : rad (beam ``j`` at ``angle_min + j * angle_increment`` in the
        laser frame). time_increment : s between beams. scan_period : s between sweeps.
    range_min, range_max : m.
    """

    stamp: NDArray[np.float64]
    ranges: NDArray[np.float32]
    angle_min: float
    angle_increment: float
    time_increment: float
    scan_period: float
    range_min: float
    range_max: float


def laser_scans(sim: Simulation) -> LaserScans:
    """Reconstruct each sweep's ranges from the simulated points (see the module docstring)."""
    s = sim.survey
    tr = sim.truth
    dirs, ray_dt = ray_directions(sim.sensor)
    n_beams = len(dirs)
    step = float(ray_dt[1] - ray_dt[0])
    scan_of = np.searchsorted(tr.scan_time, s.gps_time, side="right") - 1
    beam_of = np.rint((s.gps_time - tr.scan_time[scan_of]) / step).astype(np.int64)
    if np.any(scan_of < 0) or np.any(beam_of < 0) or np.any(beam_of >= n_beams):
        raise ValueError("point times do not match the simulated sweeps")
    site = tr.site.invert(tr.frame.to_orchard(s.xyz + s.origin, s.gps_time))
    rng = np.linalg.norm(site - tr.scan_site_xyz[scan_of], axis=1)
    ranges = np.full((len(tr.scan_time), n_beams), np.inf, dtype=np.float32)
    ranges[scan_of, beam_of] = rng
    half = np.deg2rad(0.5 * sim.sensor.fov_deg)
    return LaserScans(
        stamp=np.asarray(tr.scan_time, dtype=np.float64),
        ranges=ranges,
        angle_min=-half,
        angle_increment=float(np.deg2rad(sim.sensor.angular_resolution_deg)),
        time_increment=step,
        scan_period=1.0 / sim.sensor.rate_hz,
        range_min=0.01,
        range_max=sim.sensor.max_range_m + 1.0,  # noisy returns near the maximum stay valid
    )


@dataclass(frozen=True)
class BodyPoses:
    """The body (``base_link``) in the odometry frame: time (M,) s, xyz (M, 3) m (absolute
    survey-frame coordinates), quat (M, 4) ``qx, qy, qz, qw``, velocity (M, 3) m/s in the body."""

    time: NDArray[np.float64]
    xyz: NDArray[np.float64]
    quat: NDArray[np.float64]
    velocity: NDArray[np.float64]


def body_poses(sim: Simulation) -> BodyPoses:
    """The body's poses at the trajectory's times: the sensor pose less the mounting."""
    from scipy.spatial.transform import Rotation

    traj = sim.survey.trajectory
    rot = Rotation.from_euler("ZYX", traj.rpy[:, ::-1])
    sensor = traj.xyz + sim.survey.origin
    body = sensor - rot.apply(np.asarray(MOUNT_XYZ))
    vel = rot.inv().apply(np.gradient(body, traj.time, axis=0))
    return BodyPoses(traj.time.copy(), body, rot.as_quat(), vel)


def mounting_quat() -> NDArray[np.float64]:
    """The scanner's orientation in ``base_link`` (``qx, qy, qz, qw``)."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(LASER_AXES).as_quat()


def _time(types, t: float):  # type: ignore[no-untyped-def]
    ns = int(round(t * 1e9))
    return types["builtin_interfaces/msg/Time"](sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


class _Messages:
    """Builds and serialises the survey's messages for one ROS version."""

    def __init__(self, ros1: bool) -> None:
        from rosbags.typesys import Stores, get_typestore

        self.ros1 = ros1
        self.store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
        if "tf2_msgs/msg/TFMessage" not in self.store.types:  # not in the ROS 1 store
            from rosbags.typesys import get_types_from_msg

            self.store.register(
                get_types_from_msg(
                    "geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"
                )
            )
        self.types = self.store.types
        self.seq: dict[str, int] = {}

    def header(self, topic: str, t: float, frame: str):  # type: ignore[no-untyped-def]
        kw = {"stamp": _time(self.types, t), "frame_id": frame}
        if self.ros1:
            kw["seq"] = self.seq.get(topic, 0)
            self.seq[topic] = kw["seq"] + 1
        return self.types["std_msgs/msg/Header"](**kw)

    def serialize(self, msg: Any) -> memoryview:
        if self.ros1:
            return self.store.serialize_ros1(msg, msg.__msgtype__)
        return self.store.serialize_cdr(msg, msg.__msgtype__)

    def scan(self, scans: LaserScans, s: int) -> memoryview:
        msg = self.types["sensor_msgs/msg/LaserScan"](
            header=self.header(SCAN_TOPIC, float(scans.stamp[s]), LASER_FRAME),
            angle_min=scans.angle_min,
            angle_max=scans.angle_min + (scans.ranges.shape[1] - 1) * scans.angle_increment,
            angle_increment=scans.angle_increment,
            time_increment=scans.time_increment,
            scan_time=scans.scan_period,
            range_min=scans.range_min,
            range_max=scans.range_max,
            ranges=scans.ranges[s],
            intensities=np.zeros(0, dtype=np.float32),
        )
        return self.serialize(msg)

    def _transform(self, topic: str, t: float, parent: str, child: str, xyz, quat):  # type: ignore[no-untyped-def]
        T = self.types
        return T["geometry_msgs/msg/TransformStamped"](
            header=self.header(topic, t, parent),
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

    def tf(self, topic: str, t: float, parent: str, child: str, xyz: Any, quat: Any) -> memoryview:
        msg = self.types["tf2_msgs/msg/TFMessage"](
            transforms=[self._transform(topic, t, parent, child, xyz, quat)]
        )
        return self.serialize(msg)

    def odometry(self, poses: BodyPoses, k: int) -> memoryview:
        T = self.types
        p, q, v = poses.xyz[k], poses.quat[k], poses.velocity[k]
        pose = T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=float(p[0]), y=float(p[1]), z=float(p[2])),
            orientation=T["geometry_msgs/msg/Quaternion"](
                x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])
            ),
        )
        twist = T["geometry_msgs/msg/Twist"](
            linear=T["geometry_msgs/msg/Vector3"](x=float(v[0]), y=float(v[1]), z=float(v[2])),
            angular=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
        )
        msg = T["nav_msgs/msg/Odometry"](
            header=self.header(ODOM_TOPIC, float(poses.time[k]), ODOM_FRAME),
            child_frame_id=BODY_FRAME,
            pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
            twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=np.zeros(36)),
        )
        return self.serialize(msg)


def _write_all(writer, msgs: _Messages, sim: Simulation) -> None:  # type: ignore[no-untyped-def]
    """Every message, in receive-time order (a sweep is received when it ends)."""
    scans = laser_scans(sim)
    poses = body_poses(sim)
    store = msgs.store
    c_scan = writer.add_connection(SCAN_TOPIC, "sensor_msgs/msg/LaserScan", typestore=store)
    c_odom = writer.add_connection(ODOM_TOPIC, "nav_msgs/msg/Odometry", typestore=store)
    c_tf = writer.add_connection("/tf", "tf2_msgs/msg/TFMessage", typestore=store)
    c_static = writer.add_connection("/tf_static", "tf2_msgs/msg/TFMessage", typestore=store)
    t0 = float(min(scans.stamp[0], poses.time[0]))
    static = msgs.tf("/tf_static", t0, BODY_FRAME, LASER_FRAME, MOUNT_XYZ, mounting_quat())
    writer.write(c_static, int(round(t0 * 1e9)), static)
    sweep = (scans.ranges.shape[1] - 1) * scans.time_increment
    received = scans.stamp + sweep
    k = 0

    def pose(k: int) -> None:
        ns = int(round(poses.time[k] * 1e9))
        writer.write(c_odom, ns, msgs.odometry(poses, k))
        t = float(poses.time[k])
        writer.write(
            c_tf, ns, msgs.tf("/tf", t, ODOM_FRAME, BODY_FRAME, poses.xyz[k], poses.quat[k])
        )

    for s in range(len(scans.stamp)):
        while k < len(poses.time) and poses.time[k] <= received[s]:
            pose(k)
            k += 1
        writer.write(c_scan, int(round(received[s] * 1e9)), msgs.scan(scans, s))
    for k2 in range(k, len(poses.time)):
        pose(k2)


def write_rosbag1(path: str | Path, sim: Simulation, overwrite: bool = True) -> Path:
    """Write ``sim`` as a ROS 1 ``.bag`` file (atomically)."""
    from rosbags.rosbag1 import Writer

    path = Path(path)
    with atomic_path(path, overwrite=overwrite) as tmp:
        with Writer(tmp) as writer:
            _write_all(writer, _Messages(ros1=True), sim)
    return path


def write_rosbag2(
    path: str | Path,
    sim: Simulation,
    storage: str = "mcap",
    overwrite: bool = True,
    name: str | None = None,
) -> Path:
    """Write ``sim`` as a ROS 2 bag into the folder ``path`` (``metadata.yaml`` and one ``.mcap``
    or ``.db3`` file named after the folder, or ``name`` when the folder is a temporary one to be
    renamed; other files in the folder are left alone).

    The bag is written in a hidden folder beside, then each file is renamed into place, the
    ``metadata.yaml`` last, so a failed write never leaves something that looks like a bag.
    """
    import tempfile

    from rosbags.rosbag2 import StoragePlugin, Writer

    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    plugin = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}[storage]
    with tempfile.TemporaryDirectory(prefix=".bag-part-", dir=path) as work:
        inner = Path(work) / (name or path.resolve().name)
        with Writer(inner, version=9, storage_plugin=plugin) as writer:
            _write_all(writer, _Messages(ros1=False), sim)
        files = sorted(inner.iterdir(), key=lambda p: p.name == "metadata.yaml")
        for f in files:
            with atomic_path(path / f.name, overwrite=overwrite) as tmp:
                os.replace(f, tmp)
    return path
