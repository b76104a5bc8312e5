"""Benchmark: reading a survey from a ROS bag vs reading the same points from LAZ (target <= 2x).

One simulated survey is written as LAZ (+ trajectory CSV), a ROS 2 bag (mcap and sqlite3) and a
ROS 1 bag (LaserScan at the sweep's per-beam timing, Odometry and /tf at 50 Hz, /tf_static);
each is read with ``load_survey`` (the median of ``--repeats`` warm reads in this process, and
one cold read in a fresh process: imports, JIT cache, peak RSS). Then a bag of ``--scans``
LaserScans written directly with the rosbags writer is read in a fresh process, to show that
memory follows the output points, not the bag's size.

Run: ``NUMBA_CACHE_DIR=/tmp/numba_cache python benchmarks/bench_bag.py [--full] [--scans 100000]``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

COLD = """
import json, resource, sys, time
if sys.argv[2] == "map":
    import treeloc.pipeline  # what treeloc map imports anyway (numba, scipy)
t0 = time.perf_counter()
from treeloc.io.survey import load_survey
s = load_survey(sys.argv[1])
t = time.perf_counter() - t0
rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
print(json.dumps({"s": t, "n": len(s), "rss_mb": rss}))
"""


def _cold(path: Path, context: str = "bare") -> dict[str, float]:
    """One read in a fresh process; ``context='map'``: after the pipeline's imports."""
    cmd = [sys.executable, "-c", COLD, str(path), context]
    out = subprocess.run(cmd, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def _size_mb(path: Path) -> float:
    files = (
        [path]
        if path.is_file()
        else [p for p in path.rglob("*") if p.is_file() and "truth" not in p.parts]
    )
    return sum(p.stat().st_size for p in files) / 2**20


def _machine() -> str:
    from importlib.metadata import version

    import numba
    import numpy

    from treeloc import __version__

    cpu = next(
        (
            line.split(":", 1)[1].strip()
            for line in Path("/proc/cpuinfo").read_text().splitlines()
            if line.startswith("model name")
        ),
        platform.processor(),
    )
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    return (
        f"treeloc {__version__} on {cpu}, {os.cpu_count()} logical cores (load average "
        f"{load:.1f}), "
        f"Python {platform.python_version()}, numpy {numpy.__version__}, numba "
        f"{numba.__version__}, "
        f"rosbags {version('rosbags')}"
    )


def _big_bag(path: Path, n_scans: int, beams: int = 181) -> int:
    """A ROS 2 (mcap) bag of n_scans LaserScans at 25 Hz and Odometry at 50 Hz; returns beams."""
    import numpy as np
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    T = store.types
    rng = np.random.default_rng(0)
    t0 = 1.7e9

    def stamp(t: float):  # type: ignore[no-untyped-def]
        ns = int(round(t * 1e9))
        return T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9)

    def tf(parent: str, child: str, t: float, xyz, quat):  # type: ignore[no-untyped-def]
        return T["geometry_msgs/msg/TransformStamped"](
            header=T["std_msgs/msg/Header"](stamp=stamp(t), frame_id=parent),
            child_frame_id=child,
            transform=T["geometry_msgs/msg/Transform"](
                translation=T["geometry_msgs/msg/Vector3"](x=xyz[0], y=xyz[1], z=xyz[2]),
                rotation=T["geometry_msgs/msg/Quaternion"](
                    x=quat[0], y=quat[1], z=quat[2], w=quat[3]
                ),
            ),
        )

    ranges = rng.uniform(1.0, 20.0, (64, beams)).astype(np.float32)
    ranges[:, ::5] = np.inf
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        c_scan = w.add_connection("/scan", "sensor_msgs/msg/LaserScan", typestore=store)
        c_odom = w.add_connection("/odom", "nav_msgs/msg/Odometry", typestore=store)
        c_static = w.add_connection("/tf_static", "tf2_msgs/msg/TFMessage", typestore=store)
        s2 = np.sqrt(0.5)
        msg = T["tf2_msgs/msg/TFMessage"](
            transforms=[tf("base_link", "laser", t0, (0.4, -0.5, 0.8), (s2, 0.0, 0.0, s2))]
        )
        w.write(c_static, int(t0 * 1e9), store.serialize_cdr(msg, msg.__msgtype__))
        zero = T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
        for k in range(2 * n_scans + 2):
            t = t0 + k / 50.0
            pose = T["geometry_msgs/msg/Pose"](
                position=T["geometry_msgs/msg/Point"](x=1.0 * (t - t0), y=0.0, z=0.0),
                orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
            )
            odo = T["nav_msgs/msg/Odometry"](
                header=T["std_msgs/msg/Header"](stamp=stamp(t), frame_id="odom"),
                child_frame_id="base_link",
                pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
                twist=T["geometry_msgs/msg/TwistWithCovariance"](
                    twist=T["geometry_msgs/msg/Twist"](linear=zero, angular=zero),
                    covariance=np.zeros(36),
                ),
            )
            w.write(c_odom, int(t * 1e9), store.serialize_cdr(odo, odo.__msgtype__))
            if k % 2 == 1 and k // 2 < n_scans:
                scan = T["sensor_msgs/msg/LaserScan"](
                    header=T["std_msgs/msg/Header"](stamp=stamp(t), frame_id="laser"),
                    angle_min=-np.pi / 2,
                    angle_max=np.pi / 2,
                    angle_increment=np.pi / (beams - 1),
                    time_increment=1 / (360 * 75),
                    scan_time=0.04,
                    range_min=0.05,
                    range_max=30.0,
                    ranges=ranges[(k // 2) % 64],
                    intensities=np.zeros(0, np.float32),
                )
                w.write(c_scan, int(t * 1e9), store.serialize_cdr(scan, scan.__msgtype__))
    return n_scans * beams


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--full",
        action="store_true",
        help="the full-size map survey (8 M points) instead of the small one",
    )
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument(
        "--scans", type=int, default=100_000, help="LaserScans in the streaming bag (0: skip)"
    )
    args = ap.parse_args()

    from treeloc.io.survey import load_survey
    from treeloc.simulate import Scenario, simulate, write_survey

    print(_machine())
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        t0 = time.perf_counter()
        sim = simulate(
            Scenario.MAP,
            orchard_seed=0,
            seed=0,
            small=not args.full,
            rate_hz=None if args.full else 15.0,
        )
        forms = {
            "LAZ + trajectory.csv": write_survey(root / "laz", sim),
            "ROS 2 bag (mcap)": write_survey(root / "mcap", sim, format="rosbag2"),
            "ROS 2 bag (sqlite3)": write_survey(
                root / "db3", sim, format="rosbag2", bag_storage="sqlite3"
            ),
            "ROS 1 bag": write_survey(root / "ros1", sim, format="rosbag1"),
        }
        print(
            f"survey: {len(sim.survey):,} points, {len(sim.survey.trajectory):,} poses, "
            f"{len(sim.truth.scan_time):,} scans (simulated and written in "
            f"{time.perf_counter() - t0:.0f} s)"
        )
        rows = []
        for name, path in forms.items():
            load_survey(path)  # warm: imports, JIT
            times = []
            for _ in range(args.repeats):
                t1 = time.perf_counter()
                s = load_survey(path)
                times.append(time.perf_counter() - t1)
            in_map, cold = _cold(path, "map"), _cold(path)
            size = _size_mb(path)
            rows.append(
                (
                    name,
                    statistics.median(times),
                    in_map["s"],
                    cold["s"],
                    cold["rss_mb"],
                    size,
                    len(s),
                )
            )
        print(
            "warm: median of repeated reads in one process; in map: the first read in a fresh "
            "process that has imported the pipeline (numba, scipy); cold: the first read in a bare "
            "process (imports, JIT cache)"
        )
        head = (
            "form",
            "warm s",
            "x LAZ",
            "in map s",
            "x LAZ",
            "cold s",
            "x LAZ",
            "RSS MB",
            "files MB",
            "points",
        )
        print(
            "{:22s} {:>7s} {:>6s} {:>8s} {:>6s} {:>7s} {:>6s} {:>7s} {:>8s} {:>10s}".format(*head)
        )
        base = rows[0]
        for name, warm, mapped, cold_s, rss, size, n in rows:
            ratios = (warm / base[1], mapped / base[2], cold_s / base[3])
            print(
                f"{name:22s} {warm:7.3f} {ratios[0]:6.2f} {mapped:8.3f} {ratios[1]:6.2f} "
                f"{cold_s:7.3f} {ratios[2]:6.2f} {rss:7.0f} {size:8.1f} {n:10,d}"
            )
        for k, label in ((1, "warm"), (2, "in map"), (3, "cold")):
            worst = max(r[k] / base[k] for r in rows[1:])
            verdict = "met" if worst <= 2 else "NOT met"
            print(f"target: a bag read <= 2x the LAZ read ({label}): worst {worst:.2f}x, {verdict}")

        if args.scans:
            big = root / "big"
            t1 = time.perf_counter()
            beams = _big_bag(big, args.scans)
            made = time.perf_counter() - t1
            cold = _cold(big)
            out_mb = cold["n"] * 32 / 2**20  # float64 xyz + time per point
            print(
                f"streaming: {args.scans:,} LaserScans ({beams:,} beams, bag {_size_mb(big):.0f} "
                f"MB, written in {made:.0f} s): "
                f"read {cold['s']:.1f} s, {cold['n']:,} points ({out_mb:.0f} MB of output arrays), "
                f"peak RSS {cold['rss_mb']:.0f} MB"
            )


if __name__ == "__main__":
    main()
