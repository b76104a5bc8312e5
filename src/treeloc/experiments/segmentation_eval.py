"""Segmentation evaluation against simulated truth (paper 4.2, Table 1).

The paper counted by eye; we count against per-point truth labels. Per row pass, a truth tree's
*slices* are those whose points are mostly its own (majority label). Detected trees are the
tree and small-tree segments. With ``overlap[d, t]`` the number of slices of truth tree ``t``
inside detection ``d``:

- a detection's *main* tree is its largest overlap;
- **merge**: a detection holding at least half the slices of two or more truth trees;
- **split**: a truth tree that is the main tree of two or more detections, each holding at least
  a quarter of its slices;
- **true positive**: a truth tree with exactly one detection whose main tree it is and which holds
  at least half its slices, that detection not a merge;
- **false negative**: a truth tree that is none of these;
- **false positive**: a detection whose main tree covers less than a third of it (a gap, weeds or
  clutter labelled as a tree), not part of a split;
- **boundary error**: two touching truth trees (no gap slice between them), both true positives,
  whose detected boundary is more than ``max_boundary_error_slices`` from the truth boundary.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray


@dataclass
class SegmentationCounts:
    """Counts of the evaluation, summed over passes."""

    truth_trees: int = 0
    detections: int = 0
    true_positives: int = 0
    false_positives: int = 0
    false_negatives: int = 0
    merges: int = 0
    splits: int = 0
    boundary_errors: int = 0
    touching_pairs: int = 0
    passes: int = 0
    details: list[dict[str, object]] = field(default_factory=list)

    def __iadd__(self, other: SegmentationCounts) -> SegmentationCounts:
        for name in (
            "truth_trees",
            "detections",
            "true_positives",
            "false_positives",
            "false_negatives",
            "merges",
            "splits",
            "boundary_errors",
            "touching_pairs",
            "passes",
        ):
            setattr(self, name, getattr(self, name) + getattr(other, name))
        self.details.extend(other.details)
        return self

    @property
    def recall(self) -> float:
        return self.true_positives / self.truth_trees if self.truth_trees else float("nan")

    @property
    def false_positive_rate(self) -> float:
        return self.false_positives / self.truth_trees if self.truth_trees else float("nan")

    @property
    def merge_split_rate(self) -> float:
        return (self.merges + self.splits) / self.truth_trees if self.truth_trees else float("nan")


def slice_truth(
    point_slice: NDArray[np.int64],
    point_label: NDArray[np.int64],
    n_slices: int,
    min_points: int = 3,
) -> NDArray[np.int64]:
    """Majority non-negative truth label of each slice, -1 where none (shape (T,))."""
    from treeloc.experiments.truth import majority_label

    return majority_label(point_slice, point_label, n_slices, min_points)


def evaluate_pass(
    truth_slices: NDArray[np.int64],
    det_start: NDArray[np.int64],
    det_stop: NDArray[np.int64],
    max_boundary_error_slices: int = 2,
    min_tree_slices: int = 3,
) -> SegmentationCounts:
    """Evaluate one pass: truth per slice vs detected slice ranges (see module docstring)."""
    ids, n_slices_t = np.unique(truth_slices[truth_slices >= 0], return_counts=True)
    keep = n_slices_t >= min_tree_slices
    ids, n_slices_t = ids[keep], n_slices_t[keep]
    nd, nt = det_start.shape[0], ids.shape[0]
    overlap = np.zeros((nd, nt), dtype=np.int64)
    col = {int(t): k for k, t in enumerate(ids)}
    for d in range(nd):
        labels = truth_slices[det_start[d] : det_stop[d]]
        for t in labels[labels >= 0]:
            k = col.get(int(t))
            if k is not None:
                overlap[d, k] += 1
    c = SegmentationCounts(truth_trees=nt, detections=nd, passes=1)
    width = det_stop - det_start
    main = overlap.argmax(axis=1) if nt else np.full(nd, -1)
    main_overlap = overlap[np.arange(nd), main] if nt else np.zeros(nd, dtype=np.int64)
    half = overlap >= 0.5 * n_slices_t[None, :]
    is_merge = half.sum(axis=1) >= 2
    c.merges = int(is_merge.sum())
    status = np.zeros(nt, dtype=np.int64)  # 0 FN, 1 TP, 2 merged, 3 split
    split_dets = np.zeros(nd, dtype=bool)
    for k in range(nt):
        mains = np.flatnonzero((main == k) & (overlap[:, k] >= 0.25 * n_slices_t[k]))
        if is_merge[half[:, k]].any():
            status[k] = 2
        elif mains.size >= 2:
            status[k] = 3
            split_dets[mains] = True
        elif mains.size == 1 and half[mains[0], k]:
            status[k] = 1
    c.splits = int((status == 3).sum())
    c.true_positives = int((status == 1).sum())
    c.false_negatives = int((status == 0).sum())
    fp = (main_overlap < width / 3.0) & ~split_dets & ~is_merge
    c.false_positives = int(fp.sum())
    # Boundaries between touching trees, in slice units.
    det_of = {
        k: int(np.flatnonzero((main == k) & half[:, k])[0]) for k in range(nt) if status[k] == 1
    }
    change = (
        np.flatnonzero(
            (truth_slices[1:] != truth_slices[:-1])
            & (truth_slices[1:] >= 0)
            & (truth_slices[:-1] >= 0)
        )
        + 1
    )
    for pos in change:
        ka, kb = col.get(int(truth_slices[pos - 1])), col.get(int(truth_slices[pos]))
        if ka is None or kb is None:
            continue
        c.touching_pairs += 1
        if ka in det_of and kb in det_of:
            da, db = det_of[ka], det_of[kb]
            found = 0.5 * (det_stop[da] + det_start[db]) if da != db else np.nan
            err = abs(found - pos)
            if not np.isfinite(err) or err > max_boundary_error_slices:
                c.boundary_errors += 1
                c.details.append(
                    {"kind": "boundary", "slice": int(pos), "error_slices": float(err)}
                )
    for kk in np.flatnonzero(status == 0).tolist():
        c.details.append(
            {"kind": "false_negative", "tree": int(ids[kk]), "slices": int(n_slices_t[kk])}
        )
    for dd in np.flatnonzero(fp).tolist():
        c.details.append(
            {"kind": "false_positive", "start": int(det_start[dd]), "stop": int(det_stop[dd])}
        )
    for dd in np.flatnonzero(is_merge).tolist():
        trees = [int(ids[j]) for j in np.flatnonzero(half[dd])]
        c.details.append({"kind": "merge", "trees": trees})
    for kk in np.flatnonzero(status == 3).tolist():
        c.details.append({"kind": "split", "tree": int(ids[kk])})
    return c
