"""The Table 1 counter on hand-made rows whose right answer is known."""

from __future__ import annotations

import numpy as np

from treeloc.experiments.segmentation_eval import evaluate_pass, slice_truth


def _row() -> np.ndarray:
    # gap, tree 1 (10 slices) touching tree 2 (10), gap, tree 3 (8), gap
    return np.array([-1] * 5 + [1] * 10 + [2] * 10 + [-1] * 6 + [3] * 8 + [-1] * 5)


def test_perfect_segmentation() -> None:
    c = evaluate_pass(_row(), np.array([5, 15, 31]), np.array([15, 25, 39]))
    assert (
        c.true_positives,
        c.false_positives,
        c.false_negatives,
        c.merges,
        c.splits,
        c.boundary_errors,
    ) == (3, 0, 0, 0, 0, 0)
    assert c.touching_pairs == 1


def test_merge_split_miss_false_positive_and_boundary() -> None:
    row = _row()
    merged = evaluate_pass(row, np.array([5, 31]), np.array([25, 39]))
    assert merged.merges == 1 and merged.true_positives == 1 and merged.false_negatives == 0
    split = evaluate_pass(row, np.array([5, 10, 15, 31]), np.array([10, 15, 25, 39]))
    assert split.splits == 1 and split.true_positives == 2
    missed = evaluate_pass(row, np.array([5, 15, 0]), np.array([15, 25, 4]))
    assert missed.false_negatives == 1 and missed.false_positives == 1
    shifted = evaluate_pass(row, np.array([5, 19, 31]), np.array([19, 25, 39]))
    assert shifted.boundary_errors == 1 and shifted.true_positives == 3
    close = evaluate_pass(row, np.array([5, 17, 31]), np.array([17, 25, 39]))
    assert close.boundary_errors == 0


def test_slice_truth_majority() -> None:
    ps = np.array([0, 0, 0, 0, 1, 1, 1, 2])
    pl = np.array([4, 4, 4, 5, -1, -1, 7, 7])
    assert slice_truth(ps, pl, 3).tolist() == [4, -1, -1]
    assert slice_truth(ps, pl, 3, min_points=1).tolist() == [4, 7, 7]


def test_majority_label_equals_brute_force() -> None:
    from collections import Counter

    from hypothesis import given, settings
    from hypothesis import strategies as st

    from treeloc.experiments.truth import majority_label

    @settings(max_examples=60, deadline=None)
    @given(
        st.lists(st.tuples(st.integers(-1, 5), st.integers(-1, 4)), max_size=60),
        st.integers(1, 3),
        st.booleans(),
    )
    def check(points, min_points, of_total):
        g = np.array([p[0] for p in points], dtype=np.int64)
        lab = np.array([p[1] for p in points], dtype=np.int64)
        got = majority_label(g, lab, 6, min_points, of_total)
        for k in range(6):
            c = Counter(int(b) for a, b in points if a == k and b >= 0)
            if not c:
                assert got[k] == -1
                continue
            top = max(c.values())
            want = min(x for x, n in c.items() if n == top)
            enough = (sum(c.values()) if of_total else top) >= min_points
            assert got[k] == (want if enough else -1)

    check()
