"""Benchmark: ``treeloc map`` on the full simulated ``map`` survey (target: < 30 s on 2 cores).

Prints points per second end to end (read + pipeline + GeoPackage write) and the share of each
stage, and the machine. Run: ``NUMBA_CACHE_DIR=/tmp/numba_cache python benchmarks/bench_map.py``.
"""

from __future__ import annotations

import os
import platform
import tempfile
import time
from pathlib import Path


def main() -> None:
    from treeloc import __version__
    from treeloc.app import run_map
    from treeloc.io.survey import load_survey
    from treeloc.pipeline import map_survey
    from treeloc.simulate import Scenario, simulate, write_survey

    with tempfile.TemporaryDirectory() as tmp:
        folder = write_survey(Path(tmp) / "map", simulate(Scenario.MAP, orchard_seed=0, seed=0))
        run_map(folder, Path(tmp) / "warm.gpkg")  # JIT warm-up (cached kernels on later runs)
        t0 = time.perf_counter()
        survey = load_survey(folder)
        t_read = time.perf_counter() - t0
        result = map_survey(survey)
        t_pipe = time.perf_counter() - t0 - t_read
        t1 = time.perf_counter()
        run_map(folder, Path(tmp) / "map.gpkg")
        t_cmd = time.perf_counter() - t1
    n = len(survey)
    cpu = next((line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines() if line.startswith("model name")), platform.processor())
    print(f"treeloc {__version__} on {cpu}, {os.cpu_count()} cores, Python {platform.python_version()}")
    print(f"survey: {n:,} points, {len(result.passes)} row passes, {len(result.trees)} trees")
    print(f"treeloc map end to end: {t_cmd:.2f} s = {n / t_cmd:,.0f} points/s (target < 30 s)")
    stages = {"read LAZ + trajectory": t_read, **{f"pipeline: {k}": v for k, v in result.timings.items()}}
    total = t_read + t_pipe
    for k, v in stages.items():
        print(f"  {k:28s} {v:6.2f} s  {100 * v / total:5.1f}%")
    print(f"  {'GeoPackage write + checksums':28s} {max(t_cmd - total, 0):6.2f} s")


if __name__ == "__main__":
    main()
