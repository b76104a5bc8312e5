"""Benchmark of the map HMM on synthetic maps of 1e3..1e6 trees.

Measures, per map size (each in its own process, so peak memory is per size):
  * map model build time;
  * kidnapped first online step (uniform prior over all trees: full O(N) emission);
  * online step latency once converged (median over steps 20..K-1), with pruning (default
    ``prune_mass``) and exact (``prune_mass = 0``);
  * offline (forward-backward) time for a sequence of K observations;
  * correct ratios; RSS high-water mark after building the synthetic map ("map MB", includes
    the interpreter, numba and the generator) and at the end ("peak MB"; the offline run holds
    the (K, S) float64 filtered table: 0.8 GB for K = 100, S = 1e6).

Usage::

    NUMBA_CACHE_DIR=/tmp/numba_cache python benchmarks/bench_localise.py [--sizes 1000 10000 ...]
        [--steps 100] [--direction directed]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time

import numpy as np


def synthetic_map(n_trees: int, seed: int = 0, chunk: int = 50_000):
    """Vectorised synthetic map: smooth crowns of 18-32 slices, 3-7 m; rows of 20-50 trees.

    Built in chunks of trees so that the generator's temporaries stay small next to the map.
    """
    rng = np.random.default_rng(seed)
    lens = rng.integers(18, 33, size=n_trees)
    offsets = np.zeros(n_trees + 1, dtype=np.int64)
    np.cumsum(lens, out=offsets[1:])
    truth = np.empty(offsets[-1])
    for a in range(0, n_trees, chunk):
        b = min(a + chunk, n_trees)
        ln = lens[a:b]
        tree = np.repeat(np.arange(b - a), ln)
        pos = (np.arange(offsets[a], offsets[b]) - offsets[a:b][tree]) / (ln[tree] - 1.0)
        top, c1, w1 = (
            rng.uniform(3.0, 7.0, b - a),
            rng.uniform(0.25, 0.75, b - a),
            rng.uniform(0.15, 0.4, b - a),
        )
        c2, a2 = rng.uniform(0.1, 0.9, b - a), rng.uniform(0.0, 0.5, b - a)
        shape = np.exp(-0.5 * ((pos - c1[tree]) / w1[tree]) ** 2) + a2[tree] * np.exp(
            -0.5 * ((pos - c2[tree]) / 0.12) ** 2
        )
        truth[offsets[a] : offsets[b]] = top[tree] * np.maximum(shape / (1 + a2[tree]), 0.35)
    row_lens = []
    total = 0
    while total < n_trees:
        r = int(min(rng.integers(20, 51), n_trees - total))
        row_lens.append(r)
        total += r
    row_starts = np.concatenate([[0], np.cumsum(row_lens)[:-1]]).astype(np.int64)
    return truth, offsets, row_starts, rng


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def main_one(n_trees: int, steps: int, direction: str) -> dict:
    from treeloc.likelihood import default_match_likelihood
    from treeloc.localise import LocaliserConfig, MapModel, OnlineLocaliser, localise_offline
    from treeloc.signatures import Signatures

    t0 = time.perf_counter()
    truth, offsets, row_starts, rng = synthetic_map(n_trees)
    noisy = truth + rng.normal(0, 0.25, truth.size)
    np.clip(noisy, 0, None, out=noisy)
    map_sigs = Signatures(noisy, offsets)
    del noisy
    t_gen = time.perf_counter() - t0
    rss_map = _rss_mb()

    # route: K consecutive trees from the start of a random row, across rows
    r0 = int(rng.integers(0, max(1, row_starts.size - 10)))
    route = np.arange(row_starts[r0], row_starts[r0] + steps) % n_trees
    obs = []
    for i in route:
        s = truth[offsets[i] : offsets[i + 1]]
        lo, hi = int(rng.integers(0, 2)), s.size - int(rng.integers(0, 2))
        obs.append(np.clip(s[lo:hi] + rng.normal(0, 0.25, hi - lo), 0, None))
    obs_sigs = Signatures.from_list(obs)

    lik = default_match_likelihood()
    cfg = LocaliserConfig(direction=direction)
    cfg_exact = LocaliserConfig(direction=direction, prune_mass=0.0)

    # warm the JIT on a tiny map so that timings are of the kernels, not compilation
    tiny = Signatures.from_list([truth[offsets[i] : offsets[i + 1]] for i in range(40)])
    warm = OnlineLocaliser(tiny, np.array([0, 20]), lik, cfg)
    for s in obs[:3]:
        warm.step(s)
    localise_offline(tiny, np.array([0, 20]), obs_sigs.take([0, 1, 2]), lik, cfg)

    t0 = time.perf_counter()
    MapModel(map_sigs, row_starts, lik, cfg)
    t_build = time.perf_counter() - t0

    res = {}
    for name, c in (("pruned", cfg), ("exact", cfg_exact)):
        loc = OnlineLocaliser(map_sigs, row_starts, lik, c)
        times, best, support = [], [], []
        for s in obs:
            t0 = time.perf_counter()
            r = loc.step(s)
            times.append(time.perf_counter() - t0)
            best.append(r.best_tree)
            support.append(loc.last_support)
        times = np.array(times)
        res[name] = {
            "first_step_s": float(times[0]),
            "converged_median_ms": float(np.median(times[20:]) * 1e3),
            "converged_p90_ms": float(np.percentile(times[20:], 90) * 1e3),
            "correct_after_20": float(np.mean(np.array(best)[20:] == route[20:])),
            "correct_all": float(np.mean(np.array(best) == route)),
            "median_support": int(np.median(support[20:])),
        }

    t0 = time.perf_counter()
    best_off = localise_offline(map_sigs, row_starts, obs_sigs, lik, cfg).tree
    t_off = time.perf_counter() - t0

    return {
        "n_trees": n_trees,
        "n_rows": int(row_starts.size),
        "n_slices": int(offsets[-1]),
        "gen_s": t_gen,
        "build_s": t_build,
        "online": res,
        "offline_s": t_off,
        "offline_correct": float(np.mean(best_off == route)),
        "rss_after_map_mb": rss_map,
        "peak_rss_mb": _rss_mb(),
    }


def machine() -> str:
    cpu = platform.processor() or "unknown"
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    import numba

    return (
        f"{cpu}, {os.cpu_count()} logical cores, numba threads {numba.get_num_threads()}, "
        f"python {platform.python_version()}, numpy {np.__version__}, numba {numba.__version__}"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 10_000, 100_000, 1_000_000])
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--direction", default="directed")
    ap.add_argument("--one", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one:
        print(json.dumps(main_one(args.one, args.steps, args.direction)))
        return
    print(f"machine: {machine()}")
    print(f"direction={args.direction} steps={args.steps}")
    hdr = (
        f"{'trees':>9} {'build s':>8} {'kidnap s':>9} {'online ms':>10} {'p90 ms':>7} "
        f"{'exact ms':>9} {'support':>8} {'on ok':>6} {'offline s':>10} {'off ok':>7} "
        f"{'map MB':>7} {'peak MB':>8}"
    )
    print(hdr)
    for n in args.sizes:
        out = subprocess.run(
            [
                sys.executable,
                __file__,
                "--one",
                str(n),
                "--steps",
                str(args.steps),
                "--direction",
                args.direction,
            ],
            capture_output=True,
            text=True,
            check=True,
        )
        r = json.loads(out.stdout.strip().splitlines()[-1])
        p, e = r["online"]["pruned"], r["online"]["exact"]
        print(
            f"{n:>9} {r['build_s']:>8.3f} {p['first_step_s']:>9.3f} "
            f"{p['converged_median_ms']:>10.2f} {p['converged_p90_ms']:>7.2f} "
            f"{e['converged_median_ms']:>9.2f} {p['median_support']:>8} "
            f"{p['correct_after_20']:>6.3f} {r['offline_s']:>10.2f} {r['offline_correct']:>7.3f} "
            f"{r['rss_after_map_mb']:>7.0f} {r['peak_rss_mb']:>8.0f}",
            flush=True,
        )


if __name__ == "__main__":
    main()
