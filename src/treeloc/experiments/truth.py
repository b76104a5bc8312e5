"""Truth for evaluation (experiments only; the pipeline never reads ``truth/``).

A detected tree is given the truth tree whose trunk is nearest to its trunk estimate (within
``max_distance_m``), in the survey's own frame, and the side of the line its pass saw (from
``truth/passes.csv`` by time). A match is correct when truth tree *and* side agree: a line seen
from both sides is two different sequences of states in the map (paper 3.3).
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree


@dataclass(frozen=True)
class TruthKeys:
    """Per detected tree: the truth tree id (-1 none) and the side key (line, side) as int."""

    tree_id: NDArray[np.int64]
    side: NDArray[np.int64]

    def same(self, other: TruthKeys, i: NDArray[np.int64], j: NDArray[np.int64]) -> NDArray[np.bool_]:
        """Whether detections ``i`` of self and ``j`` of other are the same tree seen from the same side."""
        return (self.tree_id[i] >= 0) & (self.tree_id[i] == other.tree_id[j]) & (self.side[i] == other.side[j])


def read_truth_csv(path: Path) -> dict[str, NDArray[np.generic]]:
    with path.open() as fh:
        rows = list(csv.DictReader(fh))
    out: dict[str, NDArray[np.generic]] = {}
    for key in rows[0].keys() if rows else []:
        vals = [r[key] for r in rows]
        try:
            out[key] = np.array([float(v) for v in vals])
        except ValueError:
            out[key] = np.array(vals)
    return out


def side_key(line: NDArray[np.generic], side: NDArray[np.generic]) -> NDArray[np.int64]:
    return np.asarray(line, dtype=np.int64) * 2 + (np.asarray(side) == "right").astype(np.int64)


def assign_truth(
    x: NDArray[np.float64],
    y: NDArray[np.float64],
    time: NDArray[np.float64],
    trees: dict[str, NDArray[np.generic]],
    passes: dict[str, NDArray[np.generic]],
    max_distance_m: float = 2.0,
) -> TruthKeys:
    """Truth keys of detected trees at survey-frame (x, y) observed at ``time``.

    ``trees`` and ``passes`` are the columns of ``truth/trees.csv`` and ``truth/passes.csv``.
    """
    kind = np.asarray(trees["kind"])
    present = kind != "missing"
    tx = np.asarray(trees["x"], dtype=np.float64)[present]
    ty = np.asarray(trees["y"], dtype=np.float64)[present]
    tid = np.asarray(trees["tree_id"]).astype(np.int64)[present]
    dist, k = cKDTree(np.column_stack([tx, ty])).query(np.column_stack([x, y]))
    tree_id = np.where(dist <= max_distance_m, tid[np.minimum(k, tid.size - 1)], -1)
    t0 = np.asarray(passes["t_start"], dtype=np.float64)
    t1 = np.asarray(passes["t_end"], dtype=np.float64)
    keys = side_key(passes["line"], passes["side"])
    p = np.searchsorted(t0, time, side="right") - 1
    ok = (p >= 0) & (time <= t1[np.clip(p, 0, None)] + 1.0)
    side = np.where(ok, keys[np.clip(p, 0, None)], -1)
    return TruthKeys(tree_id=tree_id.astype(np.int64), side=side.astype(np.int64))
