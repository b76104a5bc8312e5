"""Truth for evaluation and fitting (experiments only; the pipeline never reads ``truth/``).

Labels: :func:`majority_label` is the one majority vote (a slice's or a detected tree's truth
tree from its points' labels); :func:`slice_majority_label` labels slices,
:func:`contiguous_labels` makes each tree one run where crowns interpenetrate, and
:func:`truth_states` turns ids into segmentation states.

Matches:
A detected tree is given the truth tree whose trunk is nearest to its trunk estimate (within
``max_distance_m``), in the survey's own frame, and the side of the line its pass saw (from
``truth/passes.csv`` by time). A match is correct when truth tree *and* side agree: a line seen
from both sides is two different sequences of states in the map (paper 3.3).
"""

from __future__ import annotations

import csv
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from treeloc.segment import State
from treeloc.slices import SliceFeatures, slice_of

if TYPE_CHECKING:
    from treeloc.pipeline import SurveyTrees
    from treeloc.simulate.scenarios import Truth


@dataclass(frozen=True)
class TruthKeys:
    """Per detected tree: the truth tree id (-1 none) and the side key (line, side) as int."""

    tree_id: NDArray[np.int64]
    side: NDArray[np.int64]

    def same(
        self, other: TruthKeys, i: NDArray[np.int64], j: NDArray[np.int64]
    ) -> NDArray[np.bool_]:
        """Whether detections ``i`` of self and ``j`` of other are the same tree seen from the same
        side."""
        return (
            (self.tree_id[i] >= 0)
            & (self.tree_id[i] == other.tree_id[j])
            & (self.side[i] == other.side[j])
        )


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


def majority_label(
    group: NDArray[np.integer],
    label: NDArray[np.integer],
    n_groups: int,
    min_points: int = 1,
    of_total: bool = False,
) -> NDArray[np.int64]:
    """The most frequent non-negative label in each group (ties: the smallest label).

    Parameters
    ----------
    group : (N,) int
        Group of each point (a slice, a detected tree); negative = no group.
    label : (N,) int
        Label of each point (a truth tree id); negative = unlabelled.
    n_groups : int
    min_points : int
        A group needs at least this many points of its majority label (``of_total``: this
        many labelled points in all) to get a label.

    Returns
    -------
    (n_groups,) int64, ``-1`` for groups without a label.
    """
    group = np.asarray(group).astype(np.int64).ravel()
    label = np.asarray(label).astype(np.int64).ravel()
    out = np.full(int(n_groups), -1, dtype=np.int64)
    ok = (group >= 0) & (group < n_groups) & (label >= 0)
    if not ok.any():
        return out
    pairs = np.stack([group[ok], label[ok]], axis=1)
    uniq, counts = np.unique(pairs, axis=0, return_counts=True)
    # per group: highest count first, then the smallest label
    order = np.lexsort((uniq[:, 1], -counts, uniq[:, 0]))
    uniq, counts = uniq[order], counts[order]
    first = np.r_[True, uniq[1:, 0] != uniq[:-1, 0]]
    if of_total:
        total = np.bincount(uniq[:, 0], weights=counts, minlength=int(n_groups))
        enough = total[uniq[first, 0]] >= min_points
    else:
        enough = counts[first] >= min_points
    out[uniq[first, 0][enough]] = uniq[first, 1][enough]
    return out


def slice_majority_label(
    s: np.ndarray, point_label: np.ndarray, features: SliceFeatures
) -> np.ndarray:
    """Majority non-negative label of each slice's points (truth labelling).

    Parameters
    ----------
    s : (N,) float64
        Along-row coordinate of the points (m).
    point_label : (N,) int
        Label per point (e.g. a tree id); negative means unlabelled (ground, weeds).
    features : SliceFeatures
        The slicing (``T`` slices).

    Returns
    -------
    (T,) int64
        The most frequent non-negative label of the slice's points (ties: the smallest
        label), ``-1`` for a slice without labelled points.
    """
    s = np.asarray(s, dtype=np.float64)
    point_label = np.asarray(point_label).astype(np.int64)
    if s.shape != point_label.shape:
        raise ValueError("s and point_label differ in shape")
    idx = np.asarray(slice_of(s, features)).reshape(-1)
    return majority_label(idx, point_label, features.n_slices)


def contiguous_labels(slice_tree_id: np.ndarray, min_slices: int = 3) -> np.ndarray:
    """Make each tree's slices one contiguous run (truth labelling of interpenetrating crowns).

    Where two crowns overlap, the per-slice majority label can flip back and forth; read
    literally, every flip would be a tree. Here each tree id with at least ``min_slices``
    slices spans from its first to its last slice; trees are ordered by the centre of that
    span, and where consecutive spans overlap they are cut at the middle of the overlap.
    Slices inside a span (e.g. a ray through a hole in the crown) take its id.

    Parameters
    ----------
    slice_tree_id : (T,) int
        Tree id per slice, ``-1`` where none (e.g. from :func:`slice_majority_label`).
    min_slices : int
        Ids with fewer slices are dropped (fragments: a branch of a neighbouring line, a tree
        grazed at the end of the row).

    Returns
    -------
    (T,) int64
        Cleaned ids, ``-1`` where none.
    """
    ids = np.asarray(slice_tree_id).astype(np.int64)
    out = np.full(ids.shape, -1, dtype=np.int64)
    pos = np.flatnonzero(ids >= 0)
    if pos.size == 0:
        return out
    labels, inverse, counts = np.unique(ids[pos], return_inverse=True, return_counts=True)
    first = np.full(labels.size, ids.size, dtype=np.int64)
    last = np.full(labels.size, -1, dtype=np.int64)
    np.minimum.at(first, inverse, pos)
    np.maximum.at(last, inverse, pos)
    keep = counts >= min_slices
    labels, first, end = labels[keep], first[keep], last[keep] + 1
    order = np.argsort(0.5 * (first + end), kind="stable")
    labels, first, end = labels[order], first[order], end[order]
    for k in range(1, labels.size):
        if end[k - 1] > first[k]:
            cut = (first[k] + end[k - 1]) // 2
            end[k - 1] = min(end[k - 1], cut)
            first[k] = max(first[k], cut)
    for lab, a, b in zip(labels, first, end, strict=True):
        if b > a:
            out[a:b] = lab
    return out


def truth_states(slice_tree_id: np.ndarray, small_ids: set[int] | frozenset[int]) -> np.ndarray:
    """True ``State`` per slice from the tree id of each slice.

    Parameters
    ----------
    slice_tree_id : (T,) int
        Tree id per slice, ``-1`` where no tree (e.g. from :func:`slice_majority_label`).
    small_ids : set of int
        Ids of the small trees (young replants).

    Returns
    -------
    (T,) int64
        ``GAP`` where the id is ``-1``; ``TREE`` or ``SMALL`` by kind; ``BOUNDARY`` at the
        first slice of a tree that directly follows another tree (no gap slice between).
    """
    ids = np.asarray(slice_tree_id).astype(np.int64)
    out = np.full(ids.shape, State.GAP, dtype=np.int64)
    is_tree = ids >= 0
    small = np.isin(ids, np.fromiter(small_ids, dtype=np.int64, count=len(small_ids)))
    out[is_tree & ~small] = State.TREE
    out[is_tree & small] = State.SMALL
    if ids.size > 1:
        touch = np.flatnonzero(is_tree[1:] & is_tree[:-1] & (ids[1:] != ids[:-1])) + 1
        out[touch] = State.BOUNDARY
    return out


@dataclass(frozen=True)
class SideRecall:
    """Trees found per row side of a simulated ``map`` survey, against its truth.

    Attributes
    ----------
    n_sides, n_passes : truth row passes (sides driven) and row passes found.
    n_trees : truth trees (not ``missing``) observed by the truth passes, summed over them.
    n_found : of these, the ones a detection of the pass covering that side lies within reach
        of (a one-to-one assignment per side).
    error_m : (n_found,) trunk position error of each found tree, metres.
    side : (n_found,) the truth pass (row side, index in ``truth/passes.csv``) of each.
    along_m : (n_found,) the error's along-row part (along the tangent of the detection's
        pass at its trunk), metres: the contract's "trunk error".
    tree_id : (n_found,) the truth tree of each.
    """

    n_sides: int
    n_passes: int
    n_trees: int
    n_found: int
    error_m: NDArray[np.float64]
    side: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))
    along_m: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))
    tree_id: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))

    def side_means(self, along: bool = True) -> dict[int, float]:
        """Mean trunk error (along-row, or 2D) per truth row side with a found tree."""
        err = np.abs(self.along_m) if along else self.error_m
        return {int(j): float(err[self.side == j].mean()) for j in np.unique(self.side)}


def side_recall(truth: Truth, result: SurveyTrees, reach_m: float = 1.5) -> SideRecall:
    """Tree recall and trunk errors per row side of a mapped simulated survey.

    Each found pass belongs to the truth pass it overlaps most in time; each truth pass's
    trees (at their positions in the survey frame at the time they were passed) are assigned
    one-to-one to the detections of its passes (Hungarian, within ``reach_m``).
    """
    from scipy.optimize import linear_sum_assignment

    tr, ps, ob = truth.trees, truth.passes, truth.observations
    kind = np.asarray(tr["kind"])
    oxy = np.column_stack([np.asarray(tr["orchard_x"], float), np.asarray(tr["orchard_y"], float)])
    t0, t1 = np.asarray(ps["t_start"], float), np.asarray(ps["t_end"], float)
    owner: dict[int, list[int]] = {}
    for p in result.passes:
        over = np.minimum(t1, p.row.t_end) - np.maximum(t0, p.row.t_start)
        if over.size and over.max() > 0:
            owner.setdefault(int(np.argmax(over)), []).append(p.row.row_id)
    trees = result.trees
    origin = np.asarray(result.survey.origin, float)[:2]
    n_trees = 0
    errors: list[NDArray[np.float64]] = []
    sides: list[NDArray[np.int64]] = []
    along: list[NDArray[np.float64]] = []
    found_ids: list[NDArray[np.int64]] = []
    pass_of = {p.row.row_id: p.row for p in result.passes}
    for j in range(len(t0)):
        sel = np.asarray(ob["pass_id"]) == j
        ids = np.asarray(ob["tree_id"])[sel].astype(int)
        time = np.asarray(ob["time"], float)[sel]
        present = kind[ids] != "missing"
        ids, time = ids[present], time[present]
        xy = truth.frame.from_orchard(oxy[ids], time) - origin
        det = np.flatnonzero(np.isin(trees.row_id, owner.get(j, [])))
        d = np.hypot(trees.x[det][:, None] - xy[None, :, 0], trees.y[det][:, None] - xy[None, :, 1])
        r, c = linear_sum_assignment(np.where(d <= reach_m, d, 1e6))
        n_trees += len(ids)
        ok = d[r, c] <= reach_m
        r, c = r[ok], c[ok]
        errors.append(d[r, c])
        sides.append(np.full(r.size, j, dtype=np.int64))
        a = np.zeros(r.size)
        for k, (i_det, i_tr) in enumerate(zip(det[r], c, strict=True)):
            tang = pass_of[int(trees.row_id[i_det])].tangent(np.array([trees.s_m[i_det]]))[0]
            a[k] = (trees.x[i_det] - xy[i_tr, 0]) * tang[0] + (trees.y[i_det] - xy[i_tr, 1]) * tang[
                1
            ]
        along.append(a)
        found_ids.append(ids[c].astype(np.int64))
    err = np.concatenate(errors) if errors else np.zeros(0)
    return SideRecall(
        len(t0),
        len(result.passes),
        n_trees,
        int(err.size),
        err,
        np.concatenate(sides) if sides else np.zeros(0, np.int64),
        np.concatenate(along) if along else np.zeros(0),
        np.concatenate(found_ids) if found_ids else np.zeros(0, np.int64),
    )
