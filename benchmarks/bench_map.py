"""Benchmark: ``treeloc map`` against ``laspy.read`` of the same LAZ (target: ratio <= 2).

Both are timed in one run, each in a fresh process (wall clock from the parent, so interpreter
start and imports count, as a user sees them), alternately, ``--repeats`` times, after one
``treeloc map`` that warms the numba cache and with treeloc's modules byte-compiled (as an
installed package has them; an editable install under ``PYTHONDONTWRITEBYTECODE`` would compile
them in every run); medians are printed with their ratio, the median of the pairs' ratios (a
read and the map after it: robust to a machine whose speed drifts), and the median CPU seconds
(user + sys, children included) of each with theirs (on a shared machine the wall clock follows
the load; the CPU seconds much less). A separate profiled run (cProfile, in a fresh process)
gives the stage table, and another fresh process the import times (loading the config; whether
numba got imported). ``treeloc map`` decodes the LAZ in a child process (lazrs holds the GIL
while it decodes) and maps passes in threads: the table's stages are summed over the main
thread and the pass threads; the child's CPU is only in the CPU seconds.

Measured 2026-12-18 (AMD EPYC, 2 cores shared with other jobs, load average 5-7),
``NUMBA_CACHE_DIR=/tmp/numba_speed python benchmarks/bench_map.py --survey DIR --repeats 3`` on
the simulated ``map`` survey (8.33 M points): see the README's Benchmarks section.

Run: ``NUMBA_CACHE_DIR=/tmp/numba_cache python benchmarks/bench_map.py [--survey DIR]``; without
``--survey`` the full simulated ``map`` survey (orchard 0, seed 0) is simulated first.
"""

from __future__ import annotations

import argparse
import os
import platform
import pstats
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

#: stages of the profile: (label, module file suffix, function name); cumulative seconds
STAGES = (
    ("read LAZ (waiting for its child)", "io/las.py", "read_points|__iter__"),
    ("read trajectory CSV", "io/trajectory.py", "read_trajectory"),
    ("rows: find passes", "treeloc/rows.py", "find_row_passes"),
    ("rows: points of each pass", "treeloc/rows.py", "pass_point_indices|pass_points"),
    ("rows: row coordinates", "treeloc/rows.py", "row_coordinates"),
    ("ground", "treeloc/ground.py", "height_above_ground"),
    ("slices", "treeloc/slices.py", "compute_slices"),
    ("segmentation (HSMM)", "treeloc/segment.py", "segment_row"),
    ("trees and signatures", "treeloc/pipeline.py", "pass_trees"),
    ("default match likelihood", "treeloc/likelihood.py", "default_match_likelihood"),
    ("GeoPackage write", "io/mapfile.py", "write_map"),
    ("input checksums", "io/provenance.py", "file_checksum"),
    ("numba first calls (in the above)", "numba/core/dispatcher.py", "_compile_for_args"),
)

#: one ``treeloc map`` under cProfile, in the main thread and in the threads that map the
#: passes (one profile each, added up); the LAZ decoding thread (lazrs) is not profiled
PROFILED_MAP = """
import cProfile, pstats, sys
import treeloc.pipeline as pipeline
profiles = []
real = pipeline._map_pass
def profiled(*args):
    pr = cProfile.Profile()
    pr.enable()
    try:
        return real(*args)
    finally:
        pr.disable()
        profiles.append(pr)
pipeline._map_pass = profiled
from treeloc.cli import main
pr = cProfile.Profile()
pr.enable()
try:
    main(sys.argv[2:])
except SystemExit:
    pass
pr.disable()
stats = pstats.Stats(pr)
for p in profiles:
    stats.add(p)
stats.dump_stats(sys.argv[1])
"""

IMPORTS = """
import sys, time
t0 = time.perf_counter()
import treeloc.config
t1 = time.perf_counter()
numba_after_config = "numba" in sys.modules
import treeloc.app, treeloc.pipeline, treeloc.io.survey, treeloc.io.mapfile, treeloc.likelihood
import importlib.util, laspy
if importlib.util.find_spec("treeloc._rows_kernels"):
    import treeloc._rows_kernels
t2 = time.perf_counter()
print(t1 - t0, int(numba_after_config), t2 - t0)
"""

LASPY_READ = """
import sys, time
t0 = time.perf_counter()
import laspy
las = laspy.read(sys.argv[1])
print(time.perf_counter() - t0, len(las.points))
"""


def _run(cmd: list[str]) -> tuple[float, float, str]:
    """Wall clock, CPU seconds (user + sys of the process and its threads) and stdout of ``cmd``."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu, out


def _wall(cmd: list[str]) -> tuple[float, str]:
    wall, _cpu, out = _run(cmd)
    return wall, out


def _machine() -> str:
    cpu = next(
        (
            line.split(":", 1)[1].strip()
            for line in Path("/proc/cpuinfo").read_text().splitlines()
            if line.startswith("model name")
        ),
        platform.processor(),
    )
    return f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}"


def _load() -> str:
    try:
        return " ".join(Path("/proc/loadavg").read_text().split()[:3])
    except OSError:
        return "n/a"


def stage_table(survey: Path, out: Path, prof: Path) -> list[tuple[str, float]]:
    """Profile one ``treeloc map`` in a fresh process; cumulative seconds per stage (summed
    over the threads that map passes, so they may add up to more than the wall clock) + total."""
    cmd = [sys.executable, "-c", PROFILED_MAP, str(prof), "map"]
    wall, _ = _wall([*cmd, str(survey), "-o", str(out), "--quiet", "--overwrite"])
    stats = pstats.Stats(str(prof)).stats  # type: ignore[attr-defined]
    rows = []
    for label, suffix, name in STAGES:
        cum = sum(
            v[3]
            for (f, _line, fn), v in stats.items()
            if fn in name.split("|") and f.endswith(suffix)
        )
        rows.append((label, cum))
    rows.append(("whole command (profiled, wall)", wall))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--survey", type=Path, help="survey folder (default: simulate the map survey)")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    from treeloc import __version__

    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        survey = args.survey
        if survey is None:
            from treeloc.simulate import Scenario, simulate, write_survey

            survey = write_survey(tmp / "map", simulate(Scenario.MAP, orchard_seed=0, seed=0))
        laz = next(p for p in (survey / "points.laz", survey / "points.las") if p.is_file())
        size_mb = laz.stat().st_size / 1e6
        treeloc_map = [
            sys.executable,
            "-m",
            "treeloc",
            "map",
            str(survey),
            "-o",
            str(tmp / "m.gpkg"),
        ]
        treeloc_map += ["--quiet", "--overwrite"]
        import compileall

        import treeloc

        compileall.compile_dir(Path(treeloc.__file__).parent, quiet=2)
        print(f"treeloc {__version__} on {_machine()}; load average before: {_load()}")
        _wall(treeloc_map)  # warm the numba cache
        read_wall, read_inner, map_wall, read_cpu, map_cpu = [], [], [], [], []
        n_points = 0
        for _ in range(args.repeats):
            w, c, out = _run([sys.executable, "-c", LASPY_READ, str(laz)])
            read_wall.append(w)
            read_cpu.append(c)
            inner, n = out.split()
            read_inner.append(float(inner))
            n_points = int(n)
            w, c, _ = _run(treeloc_map)
            map_wall.append(w)
            map_cpu.append(c)
        imp_cfg, numba_loaded, imp_all = (
            float(x) for x in _wall([sys.executable, "-c", IMPORTS])[1].split()
        )
        stages = stage_table(survey, tmp / "p.gpkg", tmp / "map.prof")
        load_after = _load()
    r, ri, m = (statistics.median(v) for v in (read_wall, read_inner, map_wall))
    rc, mc = statistics.median(read_cpu), statistics.median(map_cpu)
    print(f"survey: {laz} ({size_mb:.1f} MB, {n_points:,} points)")
    print(f"fresh processes, wall clock, median of {args.repeats}:")
    print(f"  laspy.read            {r:6.2f} s  (process; the read itself {ri:.2f} s)")
    print(f"  treeloc map           {m:6.2f} s  = {n_points / m:,.0f} points/s")
    pairs = statistics.median(mw / rw for mw, rw in zip(map_wall, read_wall, strict=True))
    print(
        f"  ratio map / read      {m / r:6.2f}    (vs the read itself: {m / ri:.2f}; target <= 2)"
    )
    print(f"  median of the pairs'  {pairs:6.2f}    (each map / the read just before it)")
    print(
        f"  CPU (user+sys)        read {rc:.2f} s, map {mc:.2f} s, ratio {mc / rc:.2f} "
        "(less sensitive to the machine's load than the wall clock)"
    )
    print(
        f"imports: treeloc.config {imp_cfg:.2f} s (numba imported: "
        f"{'yes' if numba_loaded else 'no'}); "
        f"everything treeloc map imports {imp_all:.2f} s"
    )
    print("stages of one profiled treeloc map (cProfile, cumulative s, summed over threads):")
    for label, sec in stages:
        print(f"  {label:32s} {sec:6.2f}")
    print(f"load average after: {load_after} (a shared machine: compare runs at similar load)")


if __name__ == "__main__":
    main()
