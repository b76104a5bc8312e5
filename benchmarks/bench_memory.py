"""Benchmark: peak memory of ``treeloc map`` against survey size (target: 100 M points < 3 GB,
and flat: peak RSS must not grow with the survey, only with its longest row pass).

A long survey is made by repeating one simulated survey along a longer route: copy ``k`` is the
simulated ``map`` survey (full orchard, orchard 0, seed 0) moved ``k`` blocks sideways (clear of
the others) and ``k`` survey durations later, with a 10 s gap in the poses between copies. The
LAZ is written chunk by chunk with ``laspy`` (never more than one copy's coordinates in memory)
and the trajectory CSV beside it. Each size is then mapped by ``treeloc map`` in a fresh
process under ``/usr/bin/time -v`` (peak RSS = its "Maximum resident set size"; wall clock).
Every copy is the same survey, so the map of ``k`` copies must hold ``k`` times the trees and
row passes of one (checked and printed). The poses (the trajectory, read first, and the row
passes found on it) grow with the survey's duration, not its points: a fresh process that only
imports what ``treeloc map`` imports, reads the trajectory and finds the passes gives that share
("poses GB"). With ``--in-memory`` the two smallest sizes are also mapped the old way
(``map_survey(load_survey(...))``, the whole survey in memory) for comparison.

Run: ``NUMBA_CACHE_DIR=/tmp/numba_cache python benchmarks/bench_memory.py [--sizes 10,30,100]
[--work DIR] [--in-memory]``; sizes in millions of points (rounded up to whole copies).
"""

from __future__ import annotations

import argparse
import os
import platform
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

GAP_S = 10.0  # no poses (and no points) between two copies
MARGIN_M = 100.0  # between the blocks of two copies
WRITE_CHUNK = 1 << 21

IN_MEMORY = """
import sys, time
t0 = time.perf_counter()
from treeloc.io.survey import load_survey
from treeloc.pipeline import map_survey
r = map_survey(load_survey(sys.argv[1]))
print(len(r.trees), len(r.passes), r.n_points, time.perf_counter() - t0)
"""

POSES_ONLY = """
import sys
from treeloc.config import TreelocConfig
from treeloc.io.stream import open_stream
from treeloc.rows import find_row_passes
import treeloc.app, treeloc.io.mapfile, treeloc.pipeline, treeloc._rows_kernels, scipy.spatial
stream = open_stream(sys.argv[1])
print(len(stream.trajectory), len(find_row_passes(stream.trajectory, TreelocConfig().rows)))
"""


def _machine() -> str:
    cpu = next(
        (
            line.split(":", 1)[1].strip()
            for line in Path("/proc/cpuinfo").read_text().splitlines()
            if line.startswith("model name")
        ),
        platform.processor(),
    )
    mem = next(
        (
            f"{int(line.split()[1]) / 2**20:.0f} GB RAM"
            for line in Path("/proc/meminfo").read_text().splitlines()
            if line.startswith("MemTotal")
        ),
        "",
    )
    return f"{cpu}, {os.cpu_count()} cores, {mem}, Python {platform.python_version()}"


def _load() -> str:
    try:
        return " ".join(Path("/proc/loadavg").read_text().split()[:3])
    except OSError:
        return "n/a"


def base_survey(work: Path) -> Path:
    """The simulated survey that is repeated (simulated once, kept in ``work``)."""
    base = work / "base"
    if not (base / "points.laz").is_file():
        from treeloc.simulate import Scenario, simulate, write_survey

        t0 = time.perf_counter()
        write_survey(base, simulate(Scenario.MAP, orchard_seed=0, seed=0), overwrite=True)
        print(f"simulated the base survey in {time.perf_counter() - t0:.0f} s")
    return base


def write_repeated(base: Path, copies: int, out: Path) -> int:
    """``copies`` copies of ``base`` one after the other as ``out/points.laz`` +
    ``trajectory.csv``; returns the number of points. Memory: one copy's points."""
    import laspy

    from treeloc.io.atomic import atomic_path
    from treeloc.io.survey import load_survey
    from treeloc.io.trajectory import write_trajectory
    from treeloc.survey import Trajectory

    s = load_survey(base)
    traj = s.trajectory
    period = float(traj.time[-1] - traj.time[0]) + GAP_S
    step = float(np.ptp(traj.xyz[:, 0])) + MARGIN_M
    out.mkdir(parents=True, exist_ok=True)
    scale = 0.001
    header = laspy.LasHeader(point_format=6, version="1.4")
    header.offsets = np.round(s.origin)
    header.scales = np.array([scale] * 3)
    frac = s.origin - np.round(s.origin)
    with atomic_path(out / "points.laz", overwrite=True) as tmp:
        with laspy.open(tmp, mode="w", header=header) as writer:
            for k in range(copies):
                shift = np.array([k * step, 0.0, 0.0]) + frac
                for a in range(0, len(s), WRITE_CHUNK):
                    xyz = s.xyz[a : a + WRITE_CHUNK]
                    rec = laspy.ScaleAwarePointRecord.zeros(len(xyz), header=header)
                    rec.X = np.round((xyz[:, 0] + shift[0]) / scale).astype(np.int32)
                    rec.Y = np.round((xyz[:, 1] + shift[1]) / scale).astype(np.int32)
                    rec.Z = np.round((xyz[:, 2] + shift[2]) / scale).astype(np.int32)
                    rec.gps_time = s.gps_time[a : a + WRITE_CHUNK] + k * period
                    writer.write_points(rec)
    long = Trajectory(
        time=np.concatenate([traj.time + k * period for k in range(copies)]),
        xyz=np.concatenate([traj.xyz + [k * step, 0.0, 0.0] for k in range(copies)]),
        rpy=np.tile(traj.rpy, (copies, 1)),
    )
    write_trajectory(out / "trajectory.csv", long, s.origin)
    return len(s) * copies


def timed_run(cmd: list[str], log: Path) -> tuple[float, float, str]:
    """(peak RSS GB, wall s, stdout) of ``cmd`` in a fresh process under /usr/bin/time -v."""
    res = subprocess.run(
        ["/usr/bin/time", "-v", "-o", str(log), *cmd], capture_output=True, text=True
    )
    if res.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{res.stderr}")
    text = log.read_text()
    rss_kb = int(re.search(r"Maximum resident set size \(kbytes\): (\d+)", text).group(1))  # type: ignore[union-attr]
    wall = re.search(r"Elapsed \(wall clock\) time \(h:mm:ss or m:ss\): ([\d:.]+)", text).group(1)  # type: ignore[union-attr]
    sec = sum(float(x) * 60**i for i, x in enumerate(reversed(wall.split(":"))))
    return rss_kb * 1024 / 1e9, sec, res.stdout


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="10,30,100", help="millions of points, comma-separated")
    ap.add_argument("--work", type=Path, help="folder for the surveys (default: a temporary one)")
    ap.add_argument(
        "--in-memory", action="store_true", help="also map the smallest sizes in memory"
    )
    args = ap.parse_args()
    from treeloc import __version__

    sizes = sorted(float(x) * 1e6 for x in args.sizes.split(","))
    with tempfile.TemporaryDirectory() as tmp_name:
        work = args.work or Path(tmp_name)
        work.mkdir(parents=True, exist_ok=True)
        print(f"treeloc {__version__} on {_machine()}; load average before: {_load()}")
        base = base_survey(work)
        import laspy

        n_base = int(laspy.open(base / "points.laz").header.point_count)
        copies_list = sorted({max(1, int(np.ceil(n / n_base))) for n in sizes})
        print(f"base survey: {n_base:,} points; copies: {copies_list}")
        rows = []
        for copies in [1, *[c for c in copies_list if c != 1]]:
            folder = work / f"x{copies}"
            if not (folder / "trajectory.csv").is_file():
                t0 = time.perf_counter()
                n = write_repeated(base, copies, folder)
                print(f"wrote {n:,} points ({copies} copies) in {time.perf_counter() - t0:.0f} s")
            n = n_base * copies
            size_gb = (folder / "points.laz").stat().st_size / 1e9
            cmd = [sys.executable, "-m", "treeloc", "map", str(folder), "-o", str(work / "m.gpkg")]
            rss, wall, out = timed_run([*cmd, "--overwrite"], work / "time.log")
            found = re.search(r"(\d+) trees \((\d+) small\) in (\d+) row passes", out)
            trees, passes = (int(found.group(1)), int(found.group(3))) if found else (-1, -1)
            rows.append((copies, n, size_gb, rss, wall, trees, passes, 0.0, _load()))
            print(
                f"  {copies:3d} copies {n / 1e6:7.1f} M points ({size_gb:.2f} GB LAZ): peak RSS "
                f"{rss:5.2f} GB, wall {wall:7.1f} s ({n / wall / 1e6:.2f} M points/s), "
                f"{trees} trees in {passes} passes; load {rows[-1][-1]}",
                flush=True,
            )
            poses_rss, _, _ = timed_run(
                [sys.executable, "-c", POSES_ONLY, str(folder)], work / "time.log"
            )
            rows[-1] = (*rows[-1][:7], poses_rss, rows[-1][-1])  # the poses' share in place
            print(f"      poses only (trajectory + row passes): peak RSS {poses_rss:5.2f} GB")
            if args.in_memory and copies in sorted({1, *copies_list})[:2]:
                rss_m, wall_m, out_m = timed_run(
                    [sys.executable, "-c", IN_MEMORY, str(folder)], work / "time.log"
                )
                print(
                    f"      in memory (map_survey(load_survey)): peak RSS {rss_m:5.2f} GB, "
                    f"wall {wall_m:7.1f} s; trees, passes, points, s: {out_m.strip()}",
                    flush=True,
                )
    one = rows[0]
    print(f"\nmachine: {_machine()}")
    print(
        "copies  M points  LAZ GB  peak RSS GB  poses GB  wall s  trees (= copies x one?)  passes"
    )
    for copies, n, size_gb, rss, wall, trees, passes, poses, _ in rows:
        same = trees == copies * one[5] and passes == copies * one[6]
        print(
            f"{copies:6d}  {n / 1e6:8.1f}  {size_gb:6.2f}  {rss:11.2f}  {poses:8.2f}  {wall:6.0f}  "
            f"{trees:6d} ({'yes' if same else 'NO'})          {passes}"
        )
    if len(rows) > 1:
        n = np.array([r[1] for r in rows]) / 1e6
        rss = np.array([r[3] for r in rows]) * 1e3
        poses = np.array([r[7] for r in rows]) * 1e3
        slope = float(np.polyfit(n, rss, 1)[0])
        rest = float(np.polyfit(n, rss - poses, 1)[0])
        print(
            f"peak RSS slope: {slope:+.2f} MB per million points; peak RSS minus the poses' "
            f"{rest:+.2f} MB per million points (flat: ~0)"
        )
    big = rows[-1]
    verdict = "met" if big[1] >= 100e6 and big[3] < 3.0 else "see sizes"
    print(
        f"largest: {big[1] / 1e6:.1f} M points, peak RSS {big[3]:.2f} GB, {big[4]:.0f} s "
        f"(target: 100 M points < 3 GB: {verdict})"
    )


if __name__ == "__main__":
    main()
