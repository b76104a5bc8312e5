"""Exhaustive sequence matching (Table 2) against a brute-force oracle; DTW baseline."""

from __future__ import annotations

import numpy as np
import pytest

from treeloc.experiments.perturb import map_states, synthesise_query, synthetic_orchard_rows
from treeloc.experiments.sequences import (
    PAPER_TABLE2,
    DtwBackend,
    DtwProfile,
    _differences,
    _match_windows,
    dtw_per_observation,
    dtw_sequence_matching,
    exhaustive_sequence_matching,
    format_table2,
    sequence_per_observation,
    subsequence_dtw,
    table2,
)
from treeloc.likelihood import DifferenceScale
from treeloc.signatures import Descriptor, scalar_descriptor, signature_difference

SEED = 777


@pytest.fixture(scope="module")
def tiny():
    rows = synthetic_orchard_rows(np.random.default_rng(SEED), n_rows=3, trees_per_row=(6, 9))
    return rows


def _brute_force(map_rows, query, descriptor, length):
    """Double loop over query windows and map windows with the scalar Eq. 2."""
    st = map_states(map_rows)
    mh = st.volumes if descriptor.uses_volume else st.heights
    oh = query.volumes if descriptor.uses_volume else query.heights

    def diff(t, s, mirrored):
        a = np.asarray(oh[t])
        b = np.asarray(mh[s])[::-1] if mirrored else np.asarray(mh[s])
        if descriptor.is_scalar:
            f = (lambda x: x.max()) if descriptor is Descriptor.MAX_HEIGHT else (lambda x: x.sum())
            return abs(f(a) - f(b))
        return signature_difference(a, b)

    results = []
    bounds = np.append(query.row_starts, query.n_observations)
    for r in range(bounds.size - 1):
        lo, hi = bounds[r], bounds[r + 1]
        rev = query.gear[lo] < 0
        for t in range(lo, hi - length + 1):
            best, best_states = np.inf, None
            for mr in range(len(st.rows)):
                a = st.row_starts[mr]
                b = a + st.rows[mr].n_trees
                for j in range(a, b):
                    seq = [j - k for k in range(length)] if rev else [j + k for k in range(length)]
                    if min(seq) < a or max(seq) >= b:
                        continue
                    c = sum(diff(t + k, seq[k], rev) for k in range(length))
                    if c < best:
                        best, best_states = c, seq
            results.append((t, best, best_states))
    return results


@pytest.mark.parametrize("descriptor", list(Descriptor))
@pytest.mark.parametrize("reverse", [0.0, 1.0])
def test_matches_brute_force(tiny, descriptor, reverse):
    q = synthesise_query(
        tiny,
        np.random.default_rng(SEED + 1),
        0.3,
        1.0,
        0.0,
        volume_std_m3=0.05,
        reverse_prob=reverse,
    )
    st = map_states(tiny)
    d, d_m = _differences(descriptor, q, st, DifferenceScale.RAW)
    for n in (1, 2, 4):
        sm = _match_windows(d, d_m, q, st, n)
        oracle = _brute_force(tiny, q, descriptor, n)
        assert [o[0] for o in oracle] == sm.window_start.tolist()
        np.testing.assert_allclose(sm.cost, [o[1] for o in oracle], rtol=1e-9, atol=1e-9)
        np.testing.assert_array_equal(sm.states(), np.array([o[2] for o in oracle]))
        # the ratio is the oracle's all-N-correct fraction
        ok = [all(s in q.correct(o[0] + k) for k, s in enumerate(o[2])) for o in oracle]
        ratio = exhaustive_sequence_matching(tiny, q, (n,), descriptor)[n]
        assert ratio == pytest.approx(np.mean(ok))


def test_zero_noise_height_signature_is_perfect():
    rows = synthetic_orchard_rows(np.random.default_rng(SEED + 2), n_rows=6, trees_per_row=(20, 30))
    q = synthesise_query(rows, np.random.default_rng(0), 0.0, 0.0, 0.0)
    res = exhaustive_sequence_matching(rows, q, (1, 3, 10))
    assert res == {1: 1.0, 3: 1.0, 10: 1.0}
    # scalar descriptors are far weaker at N=1 under noise, better with longer sequences
    qn = synthesise_query(rows, np.random.default_rng(1), 0.25, 1.0, 0.0)
    t2 = table2(rows, qn, (1, 10))
    assert t2[Descriptor.MAX_HEIGHT][1] < t2[Descriptor.HEIGHT_SIGNATURE][1]
    assert t2[Descriptor.MAX_HEIGHT][10] > t2[Descriptor.MAX_HEIGHT][1]
    text = format_table2(t2)
    assert f"{PAPER_TABLE2[Descriptor.HEIGHT_SIGNATURE][1]:.2f}" in text


def test_per_observation_window(tiny):
    q = synthesise_query(tiny, np.random.default_rng(3), 0.0, 0.0, 0.0)
    best = sequence_per_observation(tiny, q, 3)
    assert q.is_correct(best).all()
    q = synthesise_query(tiny, np.random.default_rng(3), 0.0, 0.0, 0.0, reverse_prob=1.0)
    assert q.is_correct(sequence_per_observation(tiny, q, 3)).all()


def test_subsequence_dtw_backends_agree():
    rng = np.random.default_rng(SEED + 3)
    for _ in range(5):
        s = rng.random(300) * 5
        q = s[100:140] + rng.normal(0, 0.3, 40)
        a = subsequence_dtw(q, s, 0.1, DtwBackend.NUMBA)
        b = subsequence_dtw(q, s, 0.1, DtwBackend.DTAIDISTANCE)
        assert a[0] == pytest.approx(b[0], rel=1e-12)
        assert a[1] == b[1]
        assert np.all(np.abs(a[2] - b[2]) <= 3)  # first vs last series index on the path


def test_subsequence_dtw_exact_copy():
    rng = np.random.default_rng(SEED + 4)
    s = rng.random(500)
    d, end, aligned = subsequence_dtw(s[200:260], s)
    assert d == 0.0 and end == 259
    np.testing.assert_array_equal(aligned, np.arange(200, 260))


@pytest.mark.parametrize("profile", list(DtwProfile))
@pytest.mark.parametrize("backend", list(DtwBackend))
def test_dtw_finds_exact_copy(tiny, backend, profile):
    q = synthesise_query(tiny, np.random.default_rng(0), 0.0, 0.0, 0.0)
    res = dtw_sequence_matching(tiny, q, (1, 3), backend=backend, max_windows=8, profile=profile)
    assert res == {1: 1.0, 3: 1.0}
    assert q.is_correct(dtw_per_observation(tiny, q, 4, backend=backend, profile=profile)).all()
    qr = synthesise_query(tiny, np.random.default_rng(0), 0.0, 0.0, 0.0, reverse_prob=1.0)
    assert dtw_sequence_matching(
        tiny, qr, (3,), backend=backend, max_windows=5, profile=profile
    ) == {3: 1.0}


def test_dtw_raw_pass_blind_to_segmentation(tiny):
    """The raw-pass DTW ignores the query's segmentation: heavy errors, no noise -> all
    correct; the concatenated-signature DTW is hurt by dropped trees."""
    q = synthesise_query(tiny, np.random.default_rng(6), 0.0, 0.0, 0.6)
    raw = dtw_per_observation(tiny, q, 4, profile=DtwProfile.RAW_PASS)
    assert q.correct_ratio(raw) > 0.95


def test_scalar_descriptor_matrix_consistent(tiny):
    q = synthesise_query(tiny, np.random.default_rng(5), 0.2, 1.0, 0.0)
    st = map_states(tiny)
    d, _ = _differences(Descriptor.TOTAL_VOLUME, q, st, DifferenceScale.RAW)
    tv_q = scalar_descriptor(Descriptor.TOTAL_VOLUME, q.volumes)
    tv_m = scalar_descriptor(Descriptor.TOTAL_VOLUME, st.volumes)
    np.testing.assert_allclose(d[2, 5], abs(tv_q[2] - tv_m[5]))
