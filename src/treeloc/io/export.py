"""CSV exports (CONTRACT: TREES.csv, ROWS.csv, PLANTS.csv, MATCHES.csv, CHANGES.csv,
HISTORY.csv), written atomically; ``-`` writes to standard output."""

from __future__ import annotations

import csv
import io
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from treeloc.io.atomic import open_output
from treeloc.plants import PLANT_COLUMNS
from treeloc.treemap import HistoryTable, TreeMap

TREES_COLUMNS = (
    "tree_id",
    "row_id",
    "index",
    "x",
    "y",
    "width",
    "height",
    "volume",
    "n_points",
    "small",
    "plant_id",
)
ROWS_COLUMNS = (
    "row_id",
    "x0",
    "y0",
    "x1",
    "y1",
    "n_trees",
    "t_start",
    "t_end",
    "gear",
    "length_m",
    "line_id",
    "line_side",
)
#: PLANTS.csv columns: the plant table's
PLANTS_COLUMNS = PLANT_COLUMNS
MATCHES_COLUMNS = (
    "obs_id",
    "pass_id",
    "time",
    "x",
    "y",
    "width",
    "tree_id",
    "probability",
    "map_row_id",
    "map_index",
    "plant_id",
)
CHANGES_COLUMNS = ("plant_id", "status", "x", "y", "probability", "survey_id", "n_sides")
HISTORY_COLUMNS = (
    "plant_id",
    "survey_id",
    "time",
    "height",
    "width",
    "volume",
    "probability",
    "tree_id",
    "x",
    "y",
)

#: the output name meaning standard output
STDOUT = "-"


def _fmt(v: object) -> str:
    if isinstance(v, float | np.floating):
        return repr(float(v)) if np.isfinite(v) else ""
    if isinstance(v, bool | np.bool_):
        return "1" if v else "0"
    return str(v)


def csv_text(columns: Sequence[str], data: Mapping[str, NDArray[np.generic]]) -> str:
    """Columns of equal length as CSV text (floats at full precision, NaN as an empty field)."""
    n = len(next(iter(data.values()))) if data else 0
    fh = io.StringIO(newline="")
    w = csv.writer(fh)
    w.writerow(columns)
    cols = [list(np.asarray(data[c]).tolist()) for c in columns]
    for i in range(n):
        w.writerow([_fmt(c[i]) for c in cols])
    return fh.getvalue()


def write_csv(
    path: str | Path,
    columns: Sequence[str],
    data: Mapping[str, NDArray[np.generic]],
    overwrite: bool = True,
) -> None:
    """Write columns of equal length as CSV, atomically (``-``: stdout)."""
    text = csv_text(columns, data)
    with open_output(path, overwrite) as fh:
        fh.write(text)


def trees_csv(m: TreeMap) -> str:
    """TREES.csv text: one row per tree per row side (columns :data:`TREES_COLUMNS`)."""
    return csv_text(TREES_COLUMNS, {c: m.trees.column(c) for c in TREES_COLUMNS})


def rows_csv(m: TreeMap) -> str:
    """ROWS.csv text: one row per row pass (columns :data:`ROWS_COLUMNS`)."""
    return csv_text(ROWS_COLUMNS, {c: m.rows.column(c) for c in ROWS_COLUMNS})


def plants_csv(m: TreeMap) -> str:
    """PLANTS.csv text: one row per plant, every status (columns :data:`PLANTS_COLUMNS`)."""
    return csv_text(PLANTS_COLUMNS, {c: m.plants.column(c) for c in PLANTS_COLUMNS})


def export_trees(path: str | Path, m: TreeMap, overwrite: bool = True) -> None:
    """TREES.csv: one row per tree per row side (columns :data:`TREES_COLUMNS`)."""
    with open_output(path, overwrite) as fh:
        fh.write(trees_csv(m))


def export_rows(path: str | Path, m: TreeMap, overwrite: bool = True) -> None:
    """ROWS.csv: one row per row pass (columns :data:`ROWS_COLUMNS`)."""
    with open_output(path, overwrite) as fh:
        fh.write(rows_csv(m))


def export_plants(path: str | Path, m: TreeMap, overwrite: bool = True) -> None:
    """PLANTS.csv: one row per plant, every status (columns :data:`PLANTS_COLUMNS`)."""
    write_csv(path, PLANTS_COLUMNS, {c: m.plants.column(c) for c in PLANTS_COLUMNS}, overwrite)


def export_history(path: str | Path, h: HistoryTable, overwrite: bool = True) -> None:
    """HISTORY.csv: one row per observation of a per-side tree (columns :data:`HISTORY_COLUMNS`)."""
    write_csv(path, HISTORY_COLUMNS, {c: h.column(c) for c in HISTORY_COLUMNS}, overwrite)
