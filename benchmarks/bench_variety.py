"""Single-tree matching (Table 2, N = 1, height signature) of individual simulated trees, and why.

For each orchard seed a full-size ``map`` survey (seed 0) and ``repeat`` surveys (``--repeat``)
are simulated with ``individual`` trees, optionally with other orchard settings (``--set``,
JSON: the variety knobs of :class:`treeloc.simulate.config.OrchardConfig`) or another scan
rate; mapped; and matched as Table 2 does (:func:`treeloc.experiments.sequences.table2`, N = 1,
3, 10). N = 1 is then split by how many slices the query tree's segment is longer or shorter
than its map tree's (Eq. 1 pads the shorter with zeros, so each unmatched slice costs its full
height): this separates the trees' distinctiveness (same length) from the segmentation's
repeatability between surveys.

Run: ``NUMBA_CACHE_DIR=/tmp/numba_cache python benchmarks/bench_variety.py [--seeds 0 1]
[--repeat 1] [--set '{"sprouts_per_tree": 0}'] [--rate-hz 20]`` (about 25 s CPU per orchard
at 20 Hz).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np


def main() -> None:
    from treeloc import __version__
    from treeloc.experiments.localisation_runs import survey_rows
    from treeloc.experiments.perturb import query_from_rows
    from treeloc.experiments.sequences import Descriptor, difference_matrix, table2
    from treeloc.pipeline import map_survey
    from treeloc.signatures import Signatures
    from treeloc.simulate import Scenario, simulate
    from treeloc.simulate.config import default_orchard_config

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--repeat", type=int, nargs="+", default=[1])
    ap.add_argument("--set", default="{}", help="orchard settings, JSON")
    ap.add_argument("--rate-hz", type=float, default=20.0)
    args = ap.parse_args()
    update = {k: tuple(v) if isinstance(v, list) else v for k, v in json.loads(args.set).items()}
    cpu = platform.processor() or platform.machine()
    py = platform.python_version()
    print(f"treeloc {__version__} on {cpu}, {os.cpu_count()} cores, Python {py}")
    print(f"individual trees, {args.rate_hz:g} Hz, settings {update or 'default'}")
    desc = Descriptor.HEIGHT_SIGNATURE
    ratios: dict[int, list[float]] = {}
    split: list[tuple[int, bool]] = []
    for k in args.seeds:
        t0 = time.process_time()
        rows = {}
        for scen, s in [("map", 0)] + [("repeat", q) for q in args.repeat]:
            cfg = default_orchard_config(Scenario(scen), False, "individual").model_copy(
                update=update
            )
            sim = simulate(
                Scenario(scen), k, seed=s, small=False, orchard_config=cfg, rate_hz=args.rate_hz
            )
            rows[(scen, s)] = survey_rows(sim, map_survey(sim.survey))
        m = rows[("map", 0)]
        q = query_from_rows(m, [r for key, rr in rows.items() if key[0] == "repeat" for r in rr])
        res = table2(m, q, lengths=(1, 3, 10), descriptors=(desc,))[desc]
        for n, v in res.items():
            ratios.setdefault(n, []).append(v)
        mh = Signatures.concatenate([r.height_signatures() for r in m])
        mv = Signatures.concatenate([r.volume_signatures() for r in m])
        d = difference_matrix(desc, q.heights, q.volumes, mh, mv)
        for i in range(d.shape[0]):
            c = q.correct_values[q.correct_offsets[i] : q.correct_offsets[i + 1]]
            if c.size == 0:
                continue
            j = int(c[np.argmin(d[i, c])])
            dl = abs(int(q.heights.lengths[i]) - int(mh.lengths[j]))
            split.append((dl, bool(d[i, j] < np.delete(d[i], c).min())))
        per = ", ".join(f"N={n}: {100 * v:.1f}%" for n, v in res.items())
        print(f"orchard {k}: {per} ({time.process_time() - t0:.0f} s CPU)", flush=True)
    pooled = ", ".join(f"N={n}: {100 * np.mean(v):.1f}%" for n, v in ratios.items())
    print(f"mean over orchards: {pooled}")
    dl = np.array([s[0] for s in split])
    ok = np.array([s[1] for s in split])
    for lo, hi in ((0, 0), (1, 1), (2, 3), (4, 10**6)):
        sel = (dl >= lo) & (dl <= hi)
        if sel.any():
            label = f"{lo}" if lo == hi else (f"{lo}-{hi}" if hi < 10**6 else f">= {lo}")
            print(
                f"segment lengths {label} slices apart: {100 * sel.mean():.0f}% of query trees, "
                f"N = 1 correct {100 * ok[sel].mean():.0f}%"
            )


if __name__ == "__main__":
    main()
