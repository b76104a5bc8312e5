"""CSV exports (CONTRACT: TREES.csv, ROWS.csv, MATCHES.csv), written atomically."""

from __future__ import annotations

import csv
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from treeloc.io.atomic import atomic_path
from treeloc.io.mapfile import MapData

TREES_COLUMNS = ("tree_id", "row_id", "index", "x", "y", "width", "height", "volume", "n_points", "small")
ROWS_COLUMNS = ("row_id", "x0", "y0", "x1", "y1", "n_trees", "t_start", "t_end", "gear", "length_m")
MATCHES_COLUMNS = ("obs_id", "pass_id", "time", "x", "y", "width", "tree_id", "probability", "map_row_id", "map_index")


def _fmt(v: object) -> str:
    if isinstance(v, float | np.floating):
        return repr(float(v)) if np.isfinite(v) else ""
    if isinstance(v, bool | np.bool_):
        return "1" if v else "0"
    return str(v)


def write_csv(path: str | Path, columns: Sequence[str], data: Mapping[str, NDArray[np.generic]], overwrite: bool = True) -> None:
    """Write columns of equal length as CSV (floats at full precision), atomically."""
    n = len(next(iter(data.values()))) if data else 0
    with atomic_path(Path(path), overwrite) as tmp, tmp.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(columns)
        cols = [list(np.asarray(data[c]).tolist()) for c in columns]
        for i in range(n):
            w.writerow([_fmt(c[i]) for c in cols])


def export_trees(path: str | Path, m: MapData, overwrite: bool = True) -> None:
    write_csv(path, TREES_COLUMNS, {c: m.trees[c] for c in TREES_COLUMNS}, overwrite)


def export_rows(path: str | Path, m: MapData, overwrite: bool = True) -> None:
    write_csv(path, ROWS_COLUMNS, {c: m.rows[c] for c in ROWS_COLUMNS}, overwrite)
