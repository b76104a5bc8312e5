"""Benchmark the orchard simulator: wall time, points and points/s of a scenario.

Run: ``NUMBA_CACHE_DIR=/tmp/numba_cache python benchmarks/bench_simulate.py [--scenario map]
[--small] [--rate-hz 25] [--resolution 1] [--write DIR]``. JIT compilation is done first
(on a tiny survey) and not counted.
"""

from __future__ import annotations

import argparse
import os
import platform
import time


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenario", default="map")
    ap.add_argument("--small", action="store_true")
    ap.add_argument("--rate-hz", type=float, default=None)
    ap.add_argument("--resolution", type=float, default=1.0)
    ap.add_argument("--orchard-seed", type=int, default=0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--write", default=None, help="also write the survey to this folder")
    args = ap.parse_args()

    import numba

    from treeloc.simulate import simulate, summary, write_survey

    simulate("reverse", small=True)  # JIT warm-up
    t = time.perf_counter()
    sim = simulate(
        args.scenario,
        orchard_seed=args.orchard_seed,
        seed=args.seed,
        small=args.small,
        rate_hz=args.rate_hz,
        angular_resolution_deg=args.resolution,
    )
    wall = time.perf_counter() - t
    n = len(sim.survey)
    print(summary(sim))
    print(f"simulate wall {wall:.2f} s, {n:,} points, {n / wall:,.0f} points/s")
    if args.write:
        t = time.perf_counter()
        write_survey(args.write, sim, overwrite=True)
        print(f"write_survey wall {time.perf_counter() - t:.2f} s")
    print(
        f"machine: {platform.machine()} {platform.processor() or ''} {os.cpu_count()} cpus, "
        f"numba threads {numba.get_num_threads()}, python {platform.python_version()}"
    )


if __name__ == "__main__":
    main()
