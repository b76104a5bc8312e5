"""``treeloc batch map`` of 8 small surveys on a 2-worker local Dask cluster vs one by one.

One by one = 8 fresh ``treeloc map`` processes in sequence (what a shell loop does); batch = one
``treeloc batch map`` call (cluster start-up included). Wall clock, warm numba cache (a first
untimed run fills it). Target (issue): batch >= 1.7x faster on 2 workers.

    python benchmarks/bench_batch.py [--surveys 8] [--workers 2]
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

TREELOC = [sys.executable, "-m", "treeloc"]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--surveys", type=int, default=8)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    root = Path(tempfile.mkdtemp(prefix="bench-batch-"))
    try:
        surveys = []
        for i in range(args.surveys):
            out = root / f"s{i}"
            subprocess.run(
                [
                    *TREELOC,
                    "simulate",
                    str(out),
                    "--scenario",
                    "repeat",
                    "--small",
                    "--orchard-seed",
                    str(i % 3),
                    "--seed",
                    str(1 + i),
                    "-q",
                ],
                check=True,
            )
            surveys.append(out)
        subprocess.run(
            [*TREELOC, "map", str(surveys[0]), "-o", str(root / "warm.gpkg"), "-q"], check=True
        )
        t0 = time.perf_counter()
        for i, s in enumerate(surveys):
            subprocess.run(
                [*TREELOC, "map", str(s), "-o", str(root / f"seq{i}.gpkg"), "-q"], check=True
            )
        t_seq = time.perf_counter() - t0
        t0 = time.perf_counter()
        subprocess.run(
            [
                *TREELOC,
                "batch",
                "map",
                *map(str, surveys),
                "-o",
                str(root / "batch"),
                "--workers",
                str(args.workers),
                "-q",
            ],
            check=True,
        )
        t_batch = time.perf_counter() - t0
        print(
            f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} logical "
            "cores, "
            f"python {platform.python_version()}"
        )
        print(
            f"{args.surveys} small surveys: one by one {t_seq:.1f} s, batch on {args.workers} "
            f"workers {t_batch:.1f} s, speed-up {t_seq / t_batch:.2f}x (target >= 1.7x)"
        )
    finally:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
