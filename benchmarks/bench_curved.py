"""Curved lines and rolling terrain: row passes and trees found per side, against truth.

For each orchard seed and line radius (straight, bending either way), a simulated ``map``
survey (survey seed = orchard seed) is mapped and scored with
:func:`treeloc.experiments.truth.side_recall` (trees within 1.5 m of a detection of their side,
one to one): passes found / sides driven, trees found / truth trees, trunk error mean and 95th
percentile. Issue 14 item 3 asks for one pass per side and the recall of straight lines.

Run: ``NUMBA_CACHE_DIR=/tmp/numba_cache python benchmarks/bench_curved.py [--seeds 0 1 2]
[--radii 150 300] [--full] [--flat]``.
"""

from __future__ import annotations

import argparse
import os
import platform

import numpy as np


def main() -> None:
    from treeloc import __version__
    from treeloc.experiments.truth import side_recall
    from treeloc.pipeline import map_survey
    from treeloc.simulate import Scenario, simulate
    from treeloc.simulate.config import ROLLING_TERRAIN, default_orchard_config

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--radii", type=float, nargs="+", default=[150.0, 300.0])
    ap.add_argument("--full", action="store_true", help="full-size orchards (default: small)")
    ap.add_argument("--flat", action="store_true", help="flat ground (default: rolling)")
    args = ap.parse_args()
    small = not args.full
    cpu = platform.processor() or platform.machine()
    py = platform.python_version()
    print(f"treeloc {__version__} on {cpu}, {os.cpu_count()} cores, Python {py}")
    terrain = "flat" if args.flat else "rolling"
    print(f"{'small' if small else 'full-size'} map surveys, {terrain} terrain")
    print(
        f"{'orchard':>7} {'radius m':>9} {'passes':>8} {'trees':>9} {'err mean':>9} {'err p95':>8}"
    )
    radii: list[float | None] = [None]
    for r in args.radii:
        radii += [r, -r]
    total: dict[float | None, list[int]] = {r: [0, 0] for r in radii}
    for seed in args.seeds:
        for radius in radii:
            cfg = default_orchard_config(Scenario.MAP, small=small).model_copy(
                update={"curve_radius_m": radius, **({} if args.flat else ROLLING_TERRAIN)}
            )
            sim = simulate(Scenario.MAP, seed, seed=seed, small=small, orchard_config=cfg)
            res = side_recall(sim.truth, map_survey(sim.survey))
            total[radius][0] += res.n_found
            total[radius][1] += res.n_trees
            label = "straight" if radius is None else f"{radius:g}"
            print(
                f"{seed:>7} {label:>9} {res.n_passes:>3} / {res.n_sides:<2} "
                f"{res.n_found:>4}/{res.n_trees:<4} {np.mean(res.error_m):>9.3f} "
                f"{np.percentile(res.error_m, 95):>8.3f}",
                flush=True,
            )
    for radius, (found, n) in total.items():
        label = "straight" if radius is None else f"{radius:g} m"
        print(f"pooled {label:>9}: {found}/{n} trees found ({100.0 * found / max(n, 1):.1f}%)")


if __name__ == "__main__":
    main()
