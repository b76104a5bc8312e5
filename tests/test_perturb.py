"""Synthesised queries and injected segmentation errors: bookkeeping (paper 4.4)."""

from __future__ import annotations

import numpy as np
import pytest

from treeloc.experiments.perturb import (
    RowObservation,
    inject_segmentation_errors,
    map_states,
    query_from_rows,
    synthesise_query,
    synthetic_orchard_rows,
    truth_state_lookup,
)

SEED = 20240611


@pytest.fixture(scope="module")
def rows() -> list[RowObservation]:
    return synthetic_orchard_rows(np.random.default_rng(SEED), n_rows=3, trees_per_row=(20, 30))


def test_synthetic_rows_shape(rows):
    for r in rows:
        lengths = r.stops - r.starts
        assert lengths.min() >= 18 and lengths.max() <= 32
        tops = np.array([r.heights[a:b].max() for a, b in zip(r.starts, r.stops, strict=True)])
        assert tops.min() >= 3.0 - 1e-9 and tops.max() <= 7.0 + 1e-9
        assert 20 <= r.n_trees <= 30
    ids = np.concatenate([r.truth_ids for r in rows])
    assert np.unique(ids).size == ids.size


def test_zero_noise_query_equals_map(rows):
    st = map_states(rows)
    q = synthesise_query(rows, np.random.default_rng(1), 0.0, 0.0, 0.0)
    assert q.n_observations == st.n_states
    np.testing.assert_array_equal(q.heights.values, st.heights.values)
    np.testing.assert_array_equal(q.heights.offsets, st.heights.offsets)
    np.testing.assert_array_equal(q.volumes.values, st.volumes.values)
    np.testing.assert_array_equal(np.diff(q.correct_offsets), 1)
    np.testing.assert_array_equal(q.correct_values, np.arange(st.n_states))
    np.testing.assert_array_equal(q.row_starts, st.row_starts)
    assert q.correct_ratio(np.arange(st.n_states)) == 1.0
    assert q.correct_ratio(np.roll(np.arange(st.n_states), 1)) == 0.0


def test_only_splits(rows):
    st = map_states(rows)
    # force every error to be a split: p = 1 and kind drawn from {1}
    import treeloc.experiments.perturb as P

    real_integers = np.random.Generator.integers

    class Rng:
        def __init__(self, seed):
            self.g = np.random.default_rng(seed)

        def __getattr__(self, name):
            return getattr(self.g, name)

        def integers(self, lo, hi=None, size=None):
            if (lo, hi) == (0, 3):
                return np.full(size, int(P.SegmentationError.SPLIT))
            return real_integers(self.g, lo, hi, size=size)

    q = synthesise_query(rows, Rng(3), 0.0, 0.0, 1.0)
    assert q.n_observations == 2 * st.n_states
    np.testing.assert_array_equal(np.diff(q.correct_offsets), 1)
    np.testing.assert_array_equal(q.correct_values, np.repeat(np.arange(st.n_states), 2))
    # the two parts tile the original signature
    for s in range(st.n_states):
        joined = np.concatenate([q.heights[2 * s], q.heights[2 * s + 1]])
        np.testing.assert_array_equal(joined, st.heights[s])
        assert q.heights[2 * s].size >= 1 and q.heights[2 * s + 1].size >= 1


def test_merges_hold_both_originals(rows):
    import treeloc.experiments.perturb as P

    st = map_states(rows)
    rng = np.random.default_rng(5)
    ids = np.stack([np.arange(10), np.full(10, -1)], axis=1)
    starts = np.arange(10) * 20
    stops = starts + 20

    # all merges: kind 0 for every tree
    class R:
        def random(self, n):
            return np.zeros(n)

        def integers(self, lo, hi, size):
            return (
                np.zeros(size, dtype=np.int64)
                if (lo, hi) == (0, 3)
                else np.ones(size, dtype=np.int64)
            )

    a, b, out_ids = P._segmentation_errors(starts, stops, ids, R(), 1.0)
    assert a.size == 5
    np.testing.assert_array_equal(a, starts[::2])
    np.testing.assert_array_equal(b, stops[1::2])
    np.testing.assert_array_equal(out_ids, np.stack([np.arange(0, 10, 2), np.arange(1, 10, 2)], 1))
    # with real randomness, on a full query: merged observations have two correct states,
    # each the two adjacent originals, and are correct on either
    q = synthesise_query(rows, rng, 0.0, 0.0, 0.5)
    counts = np.diff(q.correct_offsets)
    assert counts.max() == 2 and (counts == 2).any()
    for t in np.flatnonzero(counts == 2):
        c = q.correct(t)
        assert c[1] == c[0] + 1 and st.row_index[c[0]] == st.row_index[c[1]]
        np.testing.assert_array_equal(
            q.heights[t],
            st.rows[st.row_index[c[0]]].heights[
                st.rows[st.row_index[c[0]]].starts[
                    c[0] - st.row_starts[st.row_index[c[0]]]
                ] : st.rows[st.row_index[c[0]]].stops[c[1] - st.row_starts[st.row_index[c[0]]]]
            ],
        )
        for s in c:
            ans = np.zeros(q.n_observations, dtype=np.int64) - 1
            ans[t] = s
            assert q.is_correct(ans)[t]


def test_detection_drops_and_error_rate(rows):
    st = map_states(rows)
    q = synthesise_query(rows, np.random.default_rng(9), 0.25, 1.0, 0.3)
    covered = np.unique(q.correct_values)
    # dropped trees are in nobody's correct set; about p/3 of the trees are dropped
    missing = st.n_states - covered.size
    assert 0 < missing < 0.3 * st.n_states
    assert q.scorable.all()


def test_boundary_noise_statistics():
    rng = np.random.default_rng(SEED + 1)
    rows = synthetic_orchard_rows(rng, n_rows=8, trees_per_row=(40, 50), gap_prob=1.0)
    st = map_states(rows)
    q = synthesise_query(rows, np.random.default_rng(2), 0.0, 1.0, 0.0)
    dl = q.heights.lengths - st.heights.lengths
    # independent boundaries (gaps between all trees): width std = sqrt(2) * 1 (rounded noise)
    assert 1.1 < dl.std() < 1.8
    assert abs(dl.mean()) < 0.2


def test_reverse_rows_are_mirrored(rows):
    st = map_states(rows)
    q = synthesise_query(rows, np.random.default_rng(4), 0.0, 0.0, 0.0, reverse_prob=1.0)
    assert np.all(q.gear == -1)
    for r, lo in enumerate(st.row_starts):
        n = rows[r].n_trees
        for k in range(n):
            t = int(q.row_starts[r]) + k
            s = int(lo) + n - 1 - k
            np.testing.assert_array_equal(q.heights[t], st.heights[s][::-1])
            np.testing.assert_array_equal(q.correct(t), [s])


def test_real_rows_truth_mapping_and_sides():
    rng = np.random.default_rng(SEED + 2)
    base = synthetic_orchard_rows(rng, n_rows=2, trees_per_row=(20, 20))
    # the second row is the other side of the first line: same truth ids, other row key
    other = RowObservation(
        base[1].heights,
        base[1].volumes,
        base[1].starts,
        base[1].stops,
        base[0].truth_ids,
        row_key="other side",
    )
    map_rows = [base[0], other]
    lookup = truth_state_lookup(map_rows)
    assert lookup[(base[0].row_key, int(base[0].truth_ids[3]))].tolist() == [3]
    assert lookup[("other side", int(base[0].truth_ids[3]))].tolist() == [23]
    q = query_from_rows(map_rows, [base[0]])
    np.testing.assert_array_equal(q.correct_values, np.arange(20))
    q2 = query_from_rows(map_rows, [other])
    np.testing.assert_array_equal(q2.correct_values, np.arange(20, 40))
    # unknown truth: not scorable
    unk = RowObservation(
        base[0].heights,
        base[0].volumes,
        base[0].starts,
        base[0].stops,
        np.full(20, -1),
        row_key=base[0].row_key,
    )
    assert not query_from_rows(map_rows, [unk]).scorable.any()


def test_inject_errors_real_rows(rows):
    rng = np.random.default_rng(11)
    out = inject_segmentation_errors(rows, rng, 0.0)
    for a, b in zip(out, rows, strict=True):
        np.testing.assert_array_equal(a.starts, b.starts)
        np.testing.assert_array_equal(a.truth_ids, b.truth_ids)
    out = inject_segmentation_errors(rows, np.random.default_rng(12), 0.4)
    q = query_from_rows(rows, out)
    st = map_states(rows)
    for r_in, r_out in zip(rows, out, strict=True):
        # slices untouched; every new segment is a union of original trees or a part of one
        np.testing.assert_array_equal(r_in.heights, r_out.heights)
        for a, b, i, j in zip(
            r_out.starts, r_out.stops, r_out.truth_ids, r_out.alt_truth_ids, strict=True
        ):
            k = int(np.flatnonzero(r_in.truth_ids == i)[0])
            if j >= 0:  # merge: spans tree k and the next one, both ids acceptable
                assert r_in.truth_ids[k + 1] == j
                assert (a, b) == (r_in.starts[k], r_in.stops[k + 1])
            else:  # kept or split part: inside tree k
                assert r_in.starts[k] <= a < b <= r_in.stops[k]
    assert q.scorable.all()
    assert np.all(st.truth_ids[q.correct_values] >= 0)
