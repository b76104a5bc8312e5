"""Benchmark of stage 3.1 on one long row side: slice features and the orchard HSMM.

Measures, on a synthetic 350 m row side of ellipsoidal crowns (1750 slices of 0.2 m):
  * ``compute_slices`` on 10^6 points (target: < 1 s);
  * ``segment_row`` with the default durations (gaps up to 60 m: Dmax = 300 slices) and with
    ``gap_max_m = 8`` (Dmax = 40 slices), four-state and three-state models (target: < 50 ms
    per row).
Each timing is the median of ``--repeat`` runs after a JIT warm-up; the machine is printed.

Usage::

    NUMBA_CACHE_DIR=/tmp/numba_cache python benchmarks/bench_segment.py [--points 1000000]
        [--length-m 350] [--repeat 10] [--seed 0]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time
from collections.abc import Callable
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


def synthetic_row_points(
    n_points: int, length_m: float, seed: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Points of one row side: crowns 3.5-6.5 m wide and 3.5-7.5 m tall, some missing.

    Returns along-row ``s``, ``lateral`` and height above ground (m), each (N,): 20% ground
    returns, the rest on the crown surfaces facing the scanner; and the number of crowns.
    """
    rng = np.random.default_rng(seed)
    centres, halves, tops = [], [], []
    pos = 0.0
    while pos < length_m:
        width = float(np.clip(rng.normal(5.0, 0.6), 3.5, 6.5))
        if rng.random() > 0.08:
            centres.append(pos + width / 2)
            halves.append(width / 2)
            tops.append(rng.uniform(3.5, 7.5))
        pos += width
    centres_a, halves_a, tops_a = np.array(centres), np.array(halves), np.array(tops)
    n_ground = n_points // 5
    n_crown = n_points - n_ground
    tree = rng.integers(0, centres_a.size, n_crown)
    u = rng.uniform(-1.0, 1.0, n_crown)
    v = rng.uniform(0.0, 1.0, n_crown)
    base = 0.8
    s_crown = centres_a[tree] + u * halves_a[tree]
    half_height = 0.5 * (tops_a[tree] - base)
    z_crown = base + half_height * (1.0 + (2.0 * v - 1.0) * np.sqrt(1.0 - u**2))
    lat_crown = 3.5 - 1.2 * np.sqrt(np.clip(1.0 - u**2 - (2.0 * v - 1.0) ** 2, 0.0, None))
    s = np.concatenate([s_crown, rng.uniform(0.0, length_m, n_ground)])
    lateral = np.concatenate([lat_crown, rng.uniform(0.6, 6.0, n_ground)])
    height = np.concatenate([z_crown, rng.normal(0.0, 0.03, n_ground)])
    keep = (s >= 0.0) & (s < length_m)
    return s[keep], lateral[keep], np.clip(height[keep], 0.0, None), int(centres_a.size)


def median_seconds(fn: Callable[[], object], repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=1_000_000)
    ap.add_argument("--length-m", type=float, default=350.0)
    ap.add_argument("--repeat", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    from treeloc import __version__
    from treeloc.segment import (
        Model,
        SegmentationConfig,
        duration_log_probs,
        segment_row,
    )
    from treeloc.slices import compute_slices

    s, lateral, height, n_crowns = synthetic_row_points(args.points, args.length_m, args.seed)
    s_range = (0.0, args.length_m)
    compute_slices(s[:100], lateral[:100], height[:100], s_range=s_range)  # JIT warm-up
    print(f"treeloc {__version__} on {machine()}")
    dt = median_seconds(lambda: compute_slices(s, lateral, height, s_range=s_range), args.repeat)
    features = compute_slices(s, lateral, height, s_range=s_range)
    print(
        f"compute_slices: {s.size:,} points, {features.n_slices} slices: {dt * 1e3:.0f} ms "
        f"= {s.size / dt:,.0f} points/s (target < 1 s for 1e6 points)"
    )
    configs = {
        "four-state, default": SegmentationConfig(),
        "four-state, gap_max_m=8": SegmentationConfig(gap_max_m=8.0),
        "three-state, default": SegmentationConfig(model=Model.WELLINGTON3),
        "three-state, gap_max_m=8": SegmentationConfig(model=Model.WELLINGTON3, gap_max_m=8.0),
    }
    for label, cfg in configs.items():
        seg = segment_row(features, cfg)  # JIT warm-up
        dt = median_seconds(lambda cfg=cfg: segment_row(features, cfg), args.repeat)
        d_max = duration_log_probs(cfg).shape[1]
        print(
            f"segment_row {args.length_m:g} m row, {label} (Dmax={d_max}): {dt * 1e3:.1f} ms, "
            f"{len(seg.trees()[0])} trees of {n_crowns} (target < 50 ms)"
        )


if __name__ == "__main__":
    main()
