"""Inventory at farm scale: a map of 10^6 plants (2 x 10^6 per-side trees, each line seen from
both sides) with 20 surveys of history, one GeoPackage; time the plant association (O(N log N)),
writing the map, appending the surveys' history and a one-plant history query.

    python benchmarks/bench_inventory.py [--plants 1000000] [--surveys 20] [--out DIR] [--keep]

Prints the machine and each figure; the target of the inventory issue is a one-plant history
query under 100 ms.
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import sqlite3
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from treeloc.io.mapfile import read_history, write_map
from treeloc.likelihood import default_match_likelihood
from treeloc.plants import associate_plants
from treeloc.signatures import Signatures
from treeloc.treemap import (
    HISTORY_COLUMNS,
    ROW_COLUMNS,
    RowSlices,
    RowTable,
    SurveyTable,
    TreeMap,
    TreeTable,
)

SPACING_M = 5.5
LINE_GAP_M = 7.0
OFFSET_M = 3.5
N_SLICES = 12


def synthetic_map(n_plants: int, seed: int = 0) -> tuple[TreeTable, RowTable]:
    """Per-side trees of ``n_plants`` trees on lines of 500, each line scanned from both sides."""
    rng = np.random.default_rng(seed)
    per_line = 500
    n_lines = int(np.ceil(n_plants / per_line))
    k = np.arange(n_lines * per_line)[:n_plants]
    line, pos = k // per_line, k % per_line
    u = pos * SPACING_M + rng.normal(0, 0.2, k.size)
    v = line * LINE_GAP_M + rng.normal(0, 0.1, k.size)
    cols: dict[str, list[np.ndarray]] = {
        c: [] for c in ("tree_id", "row_id", "index", "x", "y", "s_m", "time")
    }
    paths, row_cols = (
        [],
        {c: [] for c in ROW_COLUMNS},
    )
    next_id = 0
    for r in range(2 * n_lines):
        ln, side = r // 2, (1 if r % 2 else -1)
        sel = np.flatnonzero(line == ln)
        facing = -1 if side > 0 else 1
        sel = sel if facing > 0 else sel[::-1]
        u0 = -6.0 if facing > 0 else per_line * SPACING_M + 6
        s = np.abs(u[sel] - u0)
        n = sel.size
        cols["tree_id"].append(np.arange(next_id, next_id + n))
        next_id += n
        cols["row_id"].append(np.full(n, r))
        cols["index"].append(np.arange(n))
        cols["x"].append(6.0e5 + u[sel] + rng.normal(0, 0.15, n))
        cols["y"].append(6.0e6 + v[sel] + side * 0.12 + rng.normal(0, 0.15, n))
        cols["s_m"].append(s)
        cols["time"].append(1000.0 * r + s)
        y_path = 6.0e6 + ln * LINE_GAP_M + side * OFFSET_M
        x_end = 6.0e5 + (per_line * SPACING_M + 6 if facing > 0 else -6.0)
        path = np.array([[6.0e5 + u0, y_path], [x_end, y_path]])
        paths.append(path)
        for c, val in (
            ("row_id", r),
            ("t_start", 1000.0 * r),
            ("t_end", 1000.0 * r + 900),
            ("heading", 0.0 if facing > 0 else np.pi),
            ("gear", 1),
            ("line_offset_m", OFFSET_M),
            ("n_trees", n),
            ("x0", path[0, 0]),
            ("y0", path[0, 1]),
            ("x1", path[1, 0]),
            ("y1", path[1, 1]),
            ("length_m", abs(path[1, 0] - path[0, 0])),
        ):
            row_cols[c].append(val)
    t = {c: np.concatenate(v) for c, v in cols.items()}
    n = t["tree_id"].size
    w = np.full(n, 4.6)
    t.update(
        width=w,
        height=rng.uniform(4, 7, n),
        volume=rng.uniform(5, 20, n),
        n_points=np.full(n, 500),
        small=np.zeros(n, bool),
        slice_start=((t["s_m"] - 2.3) / 0.2).astype(np.int64),
    )
    t["slice_stop"] = t["slice_start"] + N_SLICES
    sig = Signatures(rng.uniform(3, 7, n * N_SLICES), np.arange(n + 1) * N_SLICES)
    trees = TreeTable.from_columns(t, sig, sig)
    slices = {r: RowSlices(0.0, 0.2, np.zeros(1), np.zeros(1)) for r in range(2 * n_lines)}
    rows = RowTable.from_columns(
        {c: np.array(v) for c, v in row_cols.items()}, tuple(paths), slices
    )
    return trees, rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--plants", type=int, default=1_000_000)
    ap.add_argument("--surveys", type=int, default=20)
    ap.add_argument(
        "--out", type=Path, default=None, help="folder for the map (default: a temp folder)"
    )
    ap.add_argument("--keep", action="store_true", help="keep the map")
    args = ap.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix="bench-inventory-"))
    out.mkdir(parents=True, exist_ok=True)
    gpkg = out / "farm.gpkg"
    print(
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, Python "
        f"{platform.python_version()}"
    )

    t0 = time.perf_counter()
    trees, rows = synthetic_map(args.plants)
    print(
        f"synthetic map: {len(trees):,} per-side trees in {len(rows):,} row passes "
        f"({time.perf_counter() - t0:.1f} s)"
    )
    associate_plants(*synthetic_map(2000))  # compile the numba kernel outside the timing
    t0 = time.perf_counter()
    assoc = associate_plants(trees, rows)
    t_assoc = time.perf_counter() - t0
    print(
        f"plant association: {len(assoc.plants):,} plants "
        f"({np.mean(assoc.plants.n_sides == 2):.1%} two-sided) in {t_assoc:.1f} s"
    )
    # the map `treeloc map` would write for such a survey: plants, survey 0 in the history
    base = TreeMap(
        trees=trees,
        rows=rows,
        likelihood=default_match_likelihood(),
        surveys=SurveyTable.from_columns(
            {
                "survey_id": [0],
                "kind": ["map"],
                "recorded_utc": ["2026-12-01T00:00:00.000Z"],
                "fingerprint": ["0"],
                "inputs": ["[]"],
                "n_observed": [len(trees)],
                "n_recorded": [len(trees)],
                "n_new": [0],
                "n_missing": [0],
                "forced": [False],
                "time_start": [0.0],
                "time_end": [1.0],
            }
        ),
    )
    tree_map = base.with_plants()
    if gpkg.exists():
        gpkg.unlink()
    t0 = time.perf_counter()
    write_map(gpkg, tree_map)
    print(
        f"write map (plants, side trees, signatures, survey 0): {time.perf_counter() - t0:.1f} s, "
        f"{gpkg.stat().st_size / 2**20:,.0f} MiB"
    )

    # surveys 1..S: every per-side tree observed again (what `treeloc update` appends)
    rng = np.random.default_rng(1)
    t0 = time.perf_counter()
    conn = sqlite3.connect(gpkg)
    t = tree_map.trees
    for sid in range(1, args.surveys + 1):
        vals = [
            t.plant_id.tolist(),
            [sid] * len(t),
            t.tree_id.tolist(),
            (t.time + sid * 1e5).tolist(),
            (t.height * (1 + 0.01 * sid)).tolist(),
            t.width.tolist(),
            t.volume.tolist(),
            rng.uniform(0.5, 1.0, len(t)).tolist(),
            t.x.tolist(),
            t.y.tolist(),
        ]
        with conn:
            conn.execute(
                "INSERT INTO surveys (survey_id, kind, recorded_utc, fingerprint, inputs) VALUES "
                "(?, 'update', ?, ?, '[]')",
                (sid, f"2026-12-{1 + sid:02d}T00:00:00.000Z", str(sid)),
            )
            conn.executemany(
                f"INSERT INTO history ({', '.join(HISTORY_COLUMNS)}) VALUES "
                f"({', '.join('?' * 10)})",
                zip(*vals, strict=True),
            )
    n_hist = conn.execute("SELECT count(*) FROM history").fetchone()[0]
    conn.close()
    print(
        f"history: {args.surveys} surveys appended in {time.perf_counter() - t0:.1f} s; {n_hist:,} "
        "rows, "
        f"file {gpkg.stat().st_size / 2**30:.2f} GiB"
    )

    # one-plant history queries (each opens the file, as `treeloc history --plant` does)
    ids = rng.choice(tree_map.plants.plant_id, 200, replace=False)
    read_history(gpkg, int(ids[0]))  # warm the page cache for the schema
    times = []
    for pid in ids.tolist():
        t0 = time.perf_counter()
        h = read_history(gpkg, pid)
        times.append(time.perf_counter() - t0)
        assert len(h) == int(np.sum(tree_map.trees.plant_id == pid)) * (args.surveys + 1)
    times_ms = 1e3 * np.array(times)
    print(
        f"one-plant history query (read_history, {len(ids)} random plants): median "
        f"{np.median(times_ms):.2f} ms, "
        f"p95 {np.percentile(times_ms, 95):.2f} ms, max {times_ms.max():.2f} ms (target < 100 ms)"
    )
    cli = shutil.which("treeloc") or str(Path(sys.executable).with_name("treeloc"))
    t0 = time.perf_counter()
    subprocess.run(
        [
            cli,
            "history",
            str(gpkg),
            "-o",
            str(out / "h.csv"),
            "--plant",
            str(int(ids[1])),
            "--overwrite",
            "--quiet",
        ],
        check=True,
    )
    print(
        "`treeloc history --plant` end to end (process start included): "
        f"{time.perf_counter() - t0:.2f} s"
    )
    if not args.keep and args.out is None:
        shutil.rmtree(out)


if __name__ == "__main__":
    main()
