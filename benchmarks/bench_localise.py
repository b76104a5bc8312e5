"""Benchmark of the map HMM on synthetic maps of 1e3..1e6 trees: step latency, memory, time.

A synthetic orchard: rows of 20-50 trees with smooth random crowns; row r lies 3.5 m beside
row r-1 and is driven the other way (a serpentine: every row end is a U-turn into the next
row). The route drives ``--steps`` consecutive trees from the start of a random row, across
row ends, observing each tree with height noise (0.25 m) and trimmed ends; its trunks and
headings are in a rotated, shifted frame with 0.2 m trunk noise, so a turn is known only by its
relative motion.

Per map size (each in its own process) and per case (directed; undirected; mirrored with the
gear known; mirrored with the gear unknown) x transitions (turn, paper), online with the default
pruning:
  * the kidnapped first step (uniform prior: every state's emission);
  * the next steps while converging (steps 2-10, max);
  * p50 / p90 / p99 / max of the steps after that (every row end included), wall clock and
    process CPU time (the machine may be shared: CPU time is what the step itself costs);
  * the largest CPU time of a step after step 10 (``T``: it was the first step after a turn);
  * median support (states evaluated) and correct ratio after step 10.
Offline (smoothing, exact) of ``--offline-steps`` observations, each case in its own process:
time and the resident memory above the map (sampled every 5 ms) against the (K, S) float64
table the smoother no longer holds.

Usage::

    NUMBA_CACHE_DIR=/tmp/numba_cache python benchmarks/bench_localise.py [--sizes 1000 ...]
        [--steps 200] [--offline-steps 100] [--cases directed mirrored-unknown ...]
        [--transitions turn paper]

Runs with older treeloc versions too (without turn transitions: those rows are skipped).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import threading
import time

import numpy as np

CASES = ("directed", "undirected", "mirrored-known", "mirrored-unknown")
ROW_GAP_M = 3.5
TREE_M = 5.5


def synthetic_map(n_trees: int, seed: int = 0, chunk: int = 50_000):
    """Vectorised synthetic map: smooth crowns of 18-32 slices, 3-7 m; rows of 20-50 trees.

    Built in chunks of trees so that the generator's temporaries stay small next to the map.
    Returns (slice heights, offsets, row_starts, trunk_xy (N, 2), row_yaw (R,), rng).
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
    row_lens_a = np.array(row_lens)
    row_starts = np.concatenate([[0], np.cumsum(row_lens_a)[:-1]]).astype(np.int64)
    # serpentine geometry: row r at y = 3.5 r, driven +x (r even) or -x, starting where r-1 ended
    n_rows = row_lens_a.size
    sign = np.where(np.arange(n_rows) % 2 == 0, 1.0, -1.0)
    span = (row_lens_a - 1) * TREE_M * sign
    x_start = np.concatenate([[0.0], np.cumsum(span)[:-1]])
    row_of = np.repeat(np.arange(n_rows), row_lens_a)
    idx = np.arange(n_trees) - row_starts[row_of]
    trunk = np.column_stack([x_start[row_of] + sign[row_of] * TREE_M * idx, ROW_GAP_M * row_of])
    trunk += rng.normal(0, 0.2, trunk.shape)
    row_yaw = np.where(sign > 0, 0.0, np.pi)
    return truth, offsets, row_starts, trunk, row_yaw, rng


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


class PeakRss:
    """Samples the resident set size every 5 ms while active."""

    def __enter__(self) -> PeakRss:
        self.peak = _rss_mb()
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()
        return self

    def _run(self) -> None:
        while not self._stop.wait(0.005):
            self.peak = max(self.peak, _rss_mb())

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._t.join()
        self.peak = max(self.peak, _rss_mb())


def _has_turns() -> bool:
    try:
        from treeloc.localise import MapGeometry  # noqa: F401
    except ImportError:
        return False
    return True


def _setup(n_trees: int, steps: int):
    from treeloc.likelihood import default_match_likelihood
    from treeloc.signatures import Signatures

    t0 = time.perf_counter()
    truth, offsets, row_starts, trunk, row_yaw, rng = synthetic_map(n_trees)
    noisy = truth + rng.normal(0, 0.25, truth.size)
    np.clip(noisy, 0, None, out=noisy)
    map_sigs = Signatures(noisy, offsets)
    del noisy
    t_gen = time.perf_counter() - t0
    # route: consecutive trees from the start of a random row, across row ends (U-turns)
    r0 = int(rng.integers(0, max(1, row_starts.size - 12)))
    route = np.arange(row_starts[r0], row_starts[r0] + steps) % n_trees
    obs = []
    for i in route:
        s = truth[offsets[i] : offsets[i + 1]]
        lo, hi = int(rng.integers(0, 2)), s.size - int(rng.integers(0, 2))
        obs.append(np.clip(s[lo:hi] + rng.normal(0, 0.25, hi - lo), 0, None))
    # the query's own frame: rotated and shifted; trunk noise; headings of its passes
    th = float(rng.uniform(-np.pi, np.pi))
    rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    q_xy = (trunk[route] + rng.normal(0, 0.2, (route.size, 2))) @ rot.T + [1234.5, -678.9]
    row_of = np.searchsorted(row_starts, route, side="right") - 1
    heading = {int(r): float(row_yaw[r] + th + rng.normal(0, 0.01)) for r in np.unique(row_of)}
    geo_args = (trunk, row_yaw, row_of, q_xy, heading)
    return map_sigs, row_starts, route, obs, default_match_likelihood(), geo_args, t_gen


def _cfg(case: str, transitions: str, **kw):
    from treeloc.localise import LocaliserConfig

    direction = case.split("-")[0]
    if _has_turns():
        kw["transitions"] = transitions
    return LocaliserConfig(direction=direction, **kw)


def _warm(map_sigs, lik, geo_args) -> None:
    """Compile (or load) every kernel variant, serial and parallel, on a tiny map."""
    import treeloc._kernels as kernels
    from treeloc.localise import OnlineLocaliser, localise_offline
    from treeloc.signatures import Signatures

    tiny = Signatures.from_list([map_sigs[i] for i in range(60)])
    starts = np.array([0, 20, 40])
    geo = None
    # 45 steps over the tiny map's three rows (a turn at each row change): the belief is sparse
    # by the later turns, so the sparse turn step's kernels load here, not on the measured
    # map's first turn
    n_warm = 45
    turns = [None] * n_warm
    if _has_turns():
        from treeloc.localise import MapGeometry, Turn

        trunk, row_yaw = geo_args[0], geo_args[1]
        geo = MapGeometry(trunk[:60], row_yaw[:3])
        turns[3] = turns[23] = turns[43] = Turn(0.0, ROW_GAP_M, np.pi)
    original = kernels.SizedKernel.sized
    try:
        for pick in ("serial", "parallel"):
            kernels.SizedKernel.sized = lambda self, n, threshold=0, _p=pick: getattr(self, _p)  # type: ignore[method-assign]
            for case in CASES:
                for tr in ("turn", "paper"):
                    cfg = _cfg(case, tr)
                    kw = {"geometry": geo} if geo is not None else {}
                    loc = OnlineLocaliser(tiny, starts, lik, cfg, **kw)
                    gear = 1 if case == "mirrored-known" else None
                    for t in range(n_warm):
                        extra = (
                            {"turn": turns[t], "in_pass": turns[t] is None}
                            if geo is not None
                            else {}
                        )
                        loc.step(tiny[(t + 17) % 60], gear, **extra)
                    kw2 = {"geometry": geo, "turns": turns[:6]} if geo is not None else {}
                    localise_offline(tiny, starts, tiny.take(list(range(17, 23))), lik, cfg, **kw2)
    finally:
        kernels.SizedKernel.sized = original  # type: ignore[method-assign]


def _advances(geo_args) -> list:  # type: ignore[no-untyped-def]
    """The in-row odometry of the route (None per step with treeloc versions without it)."""
    try:
        from treeloc.localise import tree_advances
    except ImportError:
        return [None] * len(geo_args[3])
    _trunk, _row_yaw, row_of, q_xy, heading = geo_args
    a = tree_advances(row_of, q_xy[:, 0], q_xy[:, 1], heading)
    return [float(v) if np.isfinite(v) else None for v in a]


def main_online(n_trees: int, steps: int, cases: list[str], transitions: list[str]) -> dict:
    from treeloc.localise import OnlineLocaliser

    map_sigs, row_starts, route, obs, lik, geo_args, t_gen = _setup(n_trees, steps)
    _warm(map_sigs, lik, geo_args)
    has_turns = _has_turns()
    geo, turns = None, [None] * len(obs)
    advances: list = [None] * len(obs)
    if has_turns:
        from treeloc.localise import MapGeometry, tree_turns

        trunk, row_yaw, row_of, q_xy, heading = geo_args
        geo = MapGeometry(trunk, row_yaw)
        turns = tree_turns(row_of, q_xy[:, 0], q_xy[:, 1], heading)
        advances = _advances(geo_args)
    out: dict = {"n_trees": n_trees, "n_rows": int(row_starts.size), "gen_s": t_gen, "cases": {}}
    for case in cases:
        for tr in transitions:
            if tr == "turn" and not has_turns:
                continue
            t0 = time.perf_counter()
            loc = OnlineLocaliser(
                map_sigs,
                row_starts,
                lik,
                _cfg(case, tr),
                **({"geometry": geo} if geo is not None else {}),
            )
            t_build = time.perf_counter() - t0
            gear = 1 if case == "mirrored-known" else None
            wall, cpu, best, support = [], [], [], []
            for t, s in enumerate(obs):
                # the route's passes are known: a turn at each row change, in-pass elsewhere
                extra = (
                    {"turn": turns[t], "in_pass": t > 0 and turns[t] is None} if has_turns else {}
                )
                if advances[t] is not None:
                    extra["advance_m"] = advances[t]
                w0, c0 = time.perf_counter(), time.process_time()
                r = loc.step(s, gear, **extra)
                cpu.append(time.process_time() - c0)
                wall.append(time.perf_counter() - w0)
                best.append(r.best_tree)
                support.append(loc.last_support)
            wall_a, cpu_a = np.array(wall) * 1e3, np.array(cpu) * 1e3
            late = slice(10, None)
            out["cases"][f"{case}/{tr}"] = {
                "build_s": t_build,
                "kidnap_s": float(wall_a[0] / 1e3),
                "converging_max_ms": float(wall_a[1:10].max()),
                **{f"p{q}_ms": float(np.percentile(wall_a[late], q)) for q in (50, 90, 99)},
                "max_ms": float(wall_a[late].max()),
                "cpu_max_ms": float(cpu_a[late].max()),
                "cpu_max_at_turn": bool(np.diff(geo_args[2])[9 + int(np.argmax(cpu_a[late]))] != 0),
                **{f"cpu_p{q}_ms": float(np.percentile(cpu_a[late], q)) for q in (50, 90, 99)},
                "support_p50": int(np.median(support[10:])),
                "support_max": int(np.max(support[10:])),
                "correct_after_10": float(np.mean(np.array(best)[10:] == route[10:])),
            }
            print(json.dumps({"progress": f"{n_trees} {case}/{tr}"}), file=sys.stderr, flush=True)
    return out


def main_offline(n_trees: int, steps: int, case: str, transitions: str) -> dict:
    from treeloc.localise import localise_offline

    map_sigs, row_starts, route, obs, lik, geo_args, _ = _setup(n_trees, steps)
    _warm(map_sigs, lik, geo_args)
    from treeloc.signatures import Signatures

    obs_sigs = Signatures.from_list(obs)
    kw: dict = {}
    if _has_turns() and transitions == "turn":
        from treeloc.localise import MapGeometry, tree_turns

        trunk, row_yaw, row_of, q_xy, heading = geo_args
        kw = {
            "geometry": MapGeometry(trunk, row_yaw),
            "turns": tree_turns(row_of, q_xy[:, 0], q_xy[:, 1], heading),
        }
        adv = _advances(geo_args)
        if any(a is not None for a in adv):
            kw["advances"] = np.array([np.nan if a is None else a for a in adv])
    gear = np.ones(len(obs), dtype=np.int64) if case == "mirrored-known" else None
    import gc

    gc.collect()
    base = _rss_mb()
    t0 = time.perf_counter()
    with PeakRss() as peak:
        best = localise_offline(
            map_sigs, row_starts, obs_sigs, lik, _cfg(case, transitions), gear=gear, **kw
        ).tree
    n_states = len(map_sigs) * (2 if case.startswith("mirrored") else 1)
    return {
        "offline_s": time.perf_counter() - t0,
        "rss_before_mb": base,
        "rss_peak_above_mb": peak.peak - base,
        "full_table_mb": steps * n_states * 8 / 2**20,
        "offline_correct": float(np.mean(best == route)),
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

    load = os.getloadavg()
    return (
        f"{cpu}, {os.cpu_count()} logical cores, numba threads {numba.get_num_threads()}, "
        f"python {platform.python_version()}, numpy {np.__version__}, numba {numba.__version__}; "
        f"load average {load[0]:.1f} {load[1]:.1f} {load[2]:.1f}"
    )


def _run(args: list[str]) -> dict:
    out = subprocess.run([sys.executable, __file__, *args], capture_output=True, text=True)
    if out.returncode != 0:
        raise RuntimeError(out.stderr[-2000:])
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 10_000, 100_000, 1_000_000])
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--offline-steps", type=int, default=100)
    ap.add_argument("--cases", nargs="+", default=list(CASES), choices=CASES)
    ap.add_argument(
        "--transitions", nargs="+", default=["turn", "paper"], choices=["turn", "paper"]
    )
    ap.add_argument("--no-offline", action="store_true")
    ap.add_argument("--one", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--offline-one", nargs=3, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one:
        print(json.dumps(main_online(args.one, args.steps, args.cases, args.transitions)))
        return
    if args.offline_one:
        n, case, tr = args.offline_one
        print(json.dumps(main_offline(int(n), args.offline_steps, case, tr)))
        return
    import treeloc

    print(f"machine: {machine()}")
    print(
        f"treeloc {treeloc.__version__}; online steps={args.steps}, offline "
        f"steps={args.offline_steps}"
    )
    hdr = (
        f"{'trees':>9} {'case':>27} {'kidnap s':>8} {'conv max':>8} {'p50 ms':>7} {'p90 ms':>7} "
        f"{'p99 ms':>7} {'max ms':>7} {'cpu p99':>7} {'cpu max':>8} {'support':>8} {'ok':>6}"
    )
    print(hdr, flush=True)
    for n in args.sizes:
        r = _run(
            [
                "--one",
                str(n),
                "--steps",
                str(args.steps),
                "--cases",
                *args.cases,
                "--transitions",
                *args.transitions,
            ]
        )
        for name, c in r["cases"].items():
            print(
                f"{n:>9} {name:>27} {c['kidnap_s']:>8.3f} {c['converging_max_ms']:>8.1f} "
                f"{c['p50_ms']:>7.2f} {c['p90_ms']:>7.2f} {c['p99_ms']:>7.2f} {c['max_ms']:>7.1f} "
                f"{c['cpu_p99_ms']:>7.2f} "
                f"{c['cpu_max_ms']:>7.1f}{'T' if c['cpu_max_at_turn'] else ' '} "
                f"{c['support_p50']:>8} {c['correct_after_10']:>6.3f}",
                flush=True,
            )
    if args.no_offline:
        return
    print(f"offline (smoothing, exact), {args.offline_steps} observations:")
    print(
        f"{'trees':>9} {'case':>27} {'time s':>8} {'RSS above map MB':>17} {'(K,S) table MB':>15} "
        f"{'ok':>6}"
    )
    trans = "turn" if _has_turns() and "turn" in args.transitions else "paper"
    for n in args.sizes:
        for case in args.cases:
            r = _run(
                ["--offline-one", str(n), case, trans, "--offline-steps", str(args.offline_steps)]
            )
            print(
                f"{n:>9} {case + '/' + trans:>27} {r['offline_s']:>8.2f} "
                f"{r['rss_peak_above_mb']:>17.0f} "
                f"{r['full_table_mb']:>15.0f} {r['offline_correct']:>6.3f}",
                flush=True,
            )
    print(f"machine at the end: {machine()}")


if __name__ == "__main__":
    main()
