"""Tree segmentation of crowded rows (and of the other scenarios) against truth, per orchard.

For each orchard seed a full-size simulated survey (survey seed 0) is mapped once with the
default settings; then every pass is segmented again with each variant of
:class:`treeloc.config.SegmentationConfig` (on the pass's own slice features and trunks, as
:func:`treeloc.pipeline.process_pass` does) and counted as in Table 1
(:func:`treeloc.experiments.segmentation_eval.evaluate_pass`, majority truth per slice):
truth trees, true positives, false trees (false positives), extra detections (detections that
are neither a tree's one true positive nor a merge: false trees and the pieces of splits, and a
skirt taken for a small tree next to its own tree), merges, boundary errors, small trees found
(a small-tree segment overlapping the small truth tree), recall. Issue 14 item 5 asks, on
crowded orchards, recall >= 99.5% with the small trees found and false trees <= 0.5%.

Variants: ``paper`` (no trunk evidence and the gap-only small tree: the paper's model and the
defaults before 2026-12-18's trunk evidence), ``default`` (trunk evidence, touching small
trees), ``no-touching`` (trunk evidence, gap-only small tree), ``paper+touching`` (no trunk
evidence, touching small trees).

Run: ``NUMBA_CACHE_DIR=/tmp/numba_cache python benchmarks/bench_crowded.py
[--scenario crowded] [--trees simple|individual] [--seeds 0 1 2 3 4]
[--variants paper default touching]``.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np

VARIANTS = {
    "paper": {
        "trunk_evidence": False,
        "p_tree_to_small_touching": 0.0,
        "p_small_to_tree_touching": 0.0,
    },
    "default": {},
    "no-touching": {"p_tree_to_small_touching": 0.0, "p_small_to_tree_touching": 0.0},
    "paper+touching": {"trunk_evidence": False},
}


def orchard_passes(scenario: str, trees: str, seed: int) -> tuple[list, list, set[int]]:
    """(passes, truth per slice of each pass, small truth tree ids) of one mapped orchard."""
    from treeloc.experiments.segmentation_eval import slice_truth
    from treeloc.experiments.truth import contiguous_labels
    from treeloc.pipeline import map_survey
    from treeloc.simulate import Scenario, simulate
    from treeloc.simulate.config import default_orchard_config

    orchard = default_orchard_config(Scenario(scenario), False, trees)
    sim = simulate(scenario, orchard_seed=seed, seed=0, orchard_config=orchard)
    res = map_survey(sim.survey)
    labels = np.asarray(sim.truth.point_tree_id)
    truth = [
        contiguous_labels(slice_truth(p.point_slice, labels[p.point_index], p.features.n_slices))
        for p in res.passes
    ]
    kinds = np.asarray(sim.truth.trees["kind"])
    small = set(np.asarray(sim.truth.trees["tree_id"])[kinds == "small"].tolist())
    return res.passes, truth, small


def count(passes, truth, small_ids, cfg) -> dict[str, int]:
    """Table 1 counts of one orchard under one segmentation config, with small trees found."""
    from treeloc.experiments.segmentation_eval import SegmentationCounts, evaluate_pass
    from treeloc.segment import segment_row

    total = SegmentationCounts()
    n_small = n_small_found = 0
    for p, t in zip(passes, truth, strict=True):
        start, stop, small = segment_row(p.features, cfg, p.trunks_m).trees()
        total += evaluate_pass(t, start, stop)
        for tree in set(t[t >= 0].tolist()) & small_ids:
            idx = np.flatnonzero(t == tree)
            if idx.size < 3:  # as evaluate_pass: too few slices to count
                continue
            n_small += 1
            n_small_found += bool(np.any(small & (start <= idx[-1]) & (stop > idx[0])))
    return {
        "trees": total.truth_trees,
        "tp": total.true_positives,
        "fp": total.false_positives,
        "extra": total.detections - total.true_positives - total.merges,
        "merges": total.merges,
        "bnd": total.boundary_errors,
        "small": n_small_found,
        "small_of": n_small,
    }


def main() -> None:
    from treeloc import __version__
    from treeloc.config import SegmentationConfig

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenario", default="crowded")
    ap.add_argument("--trees", default="simple", choices=["simple", "individual"])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--variants", nargs="+", default=["paper", "default"], choices=VARIANTS)
    args = ap.parse_args()
    cpu = platform.processor() or platform.machine()
    print(
        f"treeloc {__version__} on {cpu}, {os.cpu_count()} cores, "
        f"Python {platform.python_version()}"
    )
    print(f"{args.scenario} orchards, {args.trees} trees, full size, survey seed 0")
    head = (
        f"{'orchard':>7} {'variant':>15} {'trees':>6} {'TP':>6} {'FP':>4} {'extra':>5} "
        f"{'merge':>5} {'bnd':>4} {'small':>9} {'recall%':>8}"
    )
    print(head)
    print("-" * len(head))
    pooled: dict[str, dict[str, int]] = {v: {} for v in args.variants}
    t0 = time.process_time()
    for seed in args.seeds:
        passes, truth, small_ids = orchard_passes(args.scenario, args.trees, seed)
        for v in args.variants:
            c = count(passes, truth, small_ids, SegmentationConfig(**VARIANTS[v]))
            for k, n in c.items():
                pooled[v][k] = pooled[v].get(k, 0) + n
            print(
                f"{seed:>7} {v:>15} {c['trees']:>6} {c['tp']:>6} {c['fp']:>4} {c['extra']:>5} "
                f"{c['merges']:>5} {c['bnd']:>4} {c['small']:>4}/{c['small_of']:<4} "
                f"{100.0 * c['tp'] / c['trees']:>8.2f}",
                flush=True,
            )
    for v, c in pooled.items():
        print(
            f"{'pooled':>7} {v:>15} {c['trees']:>6} {c['tp']:>6} {c['fp']:>4} {c['extra']:>5} "
            f"{c['merges']:>5} {c['bnd']:>4} {c['small']:>4}/{c['small_of']:<4} "
            f"{100.0 * c['tp'] / c['trees']:>8.2f}"
        )
    print(f"CPU time {time.process_time() - t0:.0f} s")


if __name__ == "__main__":
    main()
