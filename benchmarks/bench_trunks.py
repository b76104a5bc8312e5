"""Trunk positions per row side: along-row and 2D trunk error against the simulator's truth.

For each tree model (``simple``, ``individual``) and orchard seed, a full-size simulated survey
(survey seed 0) of the scenario is mapped once; its tree stage is then run with each trunk
method (``TreeConfig.trunk_method``: ``rising``, the earlier estimate, and ``column``, the
default) on the same segments. Trees are assigned one to one to the detections of their row
side within 1.5 m (:func:`treeloc.experiments.truth.side_recall`). Per orchard and method:
trees found, mean along-row error (the contract's "trunk error") over all trees and on the
worst side, the same for the 2D error, and the mean along-row error of the trees whose crown
is off-centre by more than 0.75 m (leaning or lopsided, as far as over the neighbour's trunk
line). Issue 14 asks for <= 0.2 m mean on every side.

Run: ``NUMBA_CACHE_DIR=/tmp/numba_cache python benchmarks/bench_trunks.py [--seeds 0 1 2 3 4]
[--trees simple individual] [--scenario map] [--lean]`` (about 20 s CPU per survey).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import time

import numpy as np


def main() -> None:
    from treeloc import __version__
    from treeloc.config import TreeConfig, TrunkMethod
    from treeloc.experiments.truth import side_recall
    from treeloc.pipeline import build_tree_table, map_survey, pass_trees
    from treeloc.simulate import Scenario, simulate
    from treeloc.simulate.config import default_orchard_config

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--trees", nargs="+", default=["simple", "individual"])
    ap.add_argument("--scenario", default="map")
    ap.add_argument(
        "--lean",
        action="store_true",
        help="30%% of the trees lean 20-35 deg (the crown over the neighbour; default 8%%, 12-25)",
    )
    args = ap.parse_args()
    cpu = platform.processor() or platform.machine()
    py = platform.python_version()
    print(f"treeloc {__version__} on {cpu}, {os.cpu_count()} cores, Python {py}")
    lean = ", 30% strongly leaning" if args.lean else ""
    print(f"full-size {args.scenario} surveys (survey seed 0{lean}); errors in m")
    print(
        f"{'trees':>10} {'orchard':>7} {'method':>7} {'found':>9} {'along':>6} {'worst':>6} "
        f"{'2d':>6} {'worst':>6} {'off-centre n, along':>20}"
    )
    pooled: dict[tuple[str, str], list[float]] = {}
    for kind in args.trees:
        for seed in args.seeds:
            t0 = time.process_time()
            scenario = Scenario(args.scenario)
            cfg = default_orchard_config(scenario, small=False, trees=kind)
            if args.lean:
                lean = {"strong_lean_fraction": 0.3, "strong_lean_deg": (20.0, 35.0)}
                cfg = cfg.model_copy(update=lean)
            sim = simulate(scenario, seed, seed=0, small=False, orchard_config=cfg)
            res = map_survey(sim.survey)
            tr = sim.truth.trees
            centre = 0.5 * (np.asarray(tr["crown_lo"], float) + np.asarray(tr["crown_hi"], float))
            for method in (TrunkMethod.RISING, TrunkMethod.COLUMN):
                tcfg = TreeConfig(trunk_method=method)
                side = res.survey.sensor_side
                per = [pass_trees(p, res.survey, side, tcfg) for p in res.passes]
                trees = build_tree_table(per, [p.row.row_id for p in res.passes])
                sr = side_recall(sim.truth, dataclasses.replace(res, trees=trees), reach_m=1.5)
                along = np.abs(sr.along_m)
                off = np.abs(centre[sr.tree_id]) > 0.75
                off_mean = float(along[off].mean()) if off.any() else float("nan")
                worst_a = max(sr.side_means(along=True).values())
                worst_d = max(sr.side_means(along=False).values())
                pooled.setdefault((kind, method.value), []).append(worst_a)
                print(
                    f"{kind:>10} {seed:>7} {method.value:>7} {sr.n_found:>4}/{sr.n_trees:<4} "
                    f"{along.mean():>6.3f} {worst_a:>6.3f} {sr.error_m.mean():>6.3f} "
                    f"{worst_d:>6.3f} {int(off.sum()):>10} {off_mean:>8.3f}",
                    flush=True,
                )
            print(f"{'':>10} ({time.process_time() - t0:.0f} s CPU)", flush=True)
    for (kind, method), w in pooled.items():
        print(f"{kind} {method}: worst side along-row mean over orchards {max(w):.3f} m")


if __name__ == "__main__":
    main()
