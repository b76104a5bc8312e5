"""Measurement behind the segmentation defaults: slice statistics, tree recovery (simulator).

On small simulated orchards (20 Hz scans, truth from the simulator's point labels), prints
  * the mean and standard deviation of the volume of true tree slices, and of the difference of
    moving averages (dma) at true boundary slices, with the maximum-likelihood fits
    (:func:`treeloc.segment.fit_likelihoods` on the training orchard);
  * the share of interior trees whose start and end both lie within 2 slices of the truth on
    the test orchards, for the default model, the default with its boundary dma likelihood set to
    the fit, every likelihood fitted, the three-state height-only baseline, and the default
    without trunk evidence (each pass segmented with the trunks it shows, as the pipeline does).

Usage::

    NUMBA_CACHE_DIR=/tmp/numba_cache python benchmarks/bench_segment_defaults.py
        [--train-seed 0] [--test-seeds 1 2]
"""

from __future__ import annotations

import argparse
import os
import platform
from pathlib import Path

import numpy as np


def machine() -> str:
    """CPU model, core count and Python version."""
    cpu = platform.processor() or platform.machine()
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.exists():
        for line in cpuinfo.read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    return f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}"


def labelled_passes(orchard_seed: int) -> list[tuple[object, np.ndarray, np.ndarray]]:
    """(slice features, true state per slice, trunks seen) of every row pass of a small
    simulated orchard."""
    from treeloc.config import TreelocConfig
    from treeloc.experiments.truth import contiguous_labels, slice_majority_label, truth_states
    from treeloc.pipeline import process_pass
    from treeloc.rows import find_row_passes, pass_points
    from treeloc.simulate import simulate

    sim = simulate(small=True, orchard_seed=orchard_seed, seed=0, rate_hz=20.0)
    cfg = TreelocConfig()
    rows = find_row_passes(sim.survey.trajectory, cfg.rows)
    in_pass = pass_points(sim.survey.gps_time, rows)
    trees = sim.truth.trees
    small_ids = set(np.asarray(trees["tree_id"])[np.asarray(trees["kind"]) == "small"].tolist())
    out = []
    for i, row in enumerate(rows):
        idx = np.flatnonzero(in_pass == i)
        if idx.size == 0:
            continue
        p = process_pass(sim.survey, row, idx, cfg)
        tid = slice_majority_label(p.point_s, sim.truth.point_tree_id[p.point_index], p.features)
        out.append((p.features, truth_states(contiguous_labels(tid), small_ids), p.trunks_m))
    return out


def recovered(passes, cfg, tol: int = 2) -> tuple[int, int]:
    """(interior true trees whose start and end the segmentation finds within ``tol``, all)."""
    from treeloc.hsmm import segments_from_states
    from treeloc.segment import State, segment_row

    n_ok = n_true = 0
    for features, states, trunks_m in passes:
        a, b, s = segments_from_states(states)
        keep = (s == State.TREE) | (s == State.SMALL)
        interior = (a[keep] > 0) & (b[keep] < features.n_slices)
        ts, te = a[keep][interior], b[keep][interior]
        ps, pe, _ = segment_row(features, cfg, trunks_m).trees()
        used = np.zeros(ps.size, dtype=bool)
        for x, y in zip(ts, te, strict=True):
            ok = (np.abs(ps - x) <= tol) & (np.abs(pe - y) <= tol) & ~used
            if ok.any():
                used[np.flatnonzero(ok)[0]] = True
                n_ok += 1
        n_true += ts.size
    return n_ok, n_true


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--train-seed", type=int, default=0)
    ap.add_argument("--test-seeds", type=int, nargs="+", default=[1, 2])
    args = ap.parse_args()

    from treeloc import __version__
    from treeloc.segment import Model, SegmentationConfig, State, fit_likelihoods

    print(f"treeloc {__version__} on {machine()}")
    train = labelled_passes(args.train_seed)
    feats = [f for f, _, _ in train]
    states = [s for _, s, _ in train]
    volume = np.concatenate([f.volume[s == State.TREE] for f, s, _ in train])
    dma = np.concatenate([f.dma[s == State.BOUNDARY] for f, s, _ in train])
    default = SegmentationConfig()
    fitted = fit_likelihoods(feats, states, default)
    print(f"training orchard {args.train_seed}: {len(train)} passes")
    print(
        f"  tree-slice volume: mean {volume.mean():.2f}, std {volume.std():.2f} m^3 "
        f"({volume.size} slices); gamma fit mean {fitted.tree_volume_m3.mean:.2f}, "
        f"std {fitted.tree_volume_m3.std:.2f}; default {default.tree_volume_m3.mean:.2f}, "
        f"{default.tree_volume_m3.std:.2f}"
    )
    print(
        f"  boundary-slice dma: mean {dma.mean():.2f}, std {dma.std():.2f} m^3 "
        f"({dma.size} slices, its Gaussian fit); default {default.boundary_dma_m3.mean:.2f}, "
        f"{default.boundary_dma_m3.std:.2f}"
    )
    variants = {
        "default": default,
        "default, boundary dma at the fit": default.model_copy(
            update={"boundary_dma_m3": fitted.boundary_dma_m3}
        ),
        "all likelihoods fitted": fitted,
        "three-state baseline": SegmentationConfig(model=Model.WELLINGTON3),
        "default, no trunk evidence": default.model_copy(update={"trunk_evidence": False}),
    }
    tests = {seed: labelled_passes(seed) for seed in args.test_seeds}
    print(f"interior trees within 2 slices, test orchards {args.test_seeds}:")
    for label, cfg in variants.items():
        per_seed = [recovered(passes, cfg) for passes in tests.values()]
        ok = sum(n for n, _ in per_seed)
        total = sum(t for _, t in per_seed)
        each = ", ".join(f"{n / t:.3f}" for n, t in per_seed)
        print(f"  {label:34s} {ok / total:.3f} of {total} ({each})")


if __name__ == "__main__":
    main()
