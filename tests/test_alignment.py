"""The query-to-map similarity: recovers a known transform, robust to wrong matches."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from treeloc.alignment import Similarity2D, fit_similarity


@settings(max_examples=30, deadline=None)
@given(
    scale=st.floats(0.9, 1.1),
    theta=st.floats(-np.pi, np.pi),
    tx=st.floats(-1e5, 1e5),
    ty=st.floats(-1e5, 1e5),
    seed=st.integers(0, 2**16),
)
def test_recovers_a_known_similarity(scale, theta, tx, ty, seed):
    rng = np.random.default_rng(seed)
    q = rng.uniform(-50, 50, size=(40, 2))
    true = Similarity2D(scale, theta, np.array([tx, ty]))
    m = true.apply(q)
    fit = fit_similarity(q, m)
    assert fit.scale == pytest.approx(scale, rel=1e-9)
    assert np.angle(np.exp(1j * (fit.theta - theta))) == pytest.approx(0.0, abs=1e-9)
    np.testing.assert_allclose(fit.apply(q), m, atol=1e-6)
    np.testing.assert_allclose(fit.inverse().apply(m), q, atol=1e-6)


def test_robust_to_wrong_matches_and_weights():
    rng = np.random.default_rng(4)
    q = np.column_stack([np.arange(60) * 5.0, np.repeat([0.0, 6.0], 30)])
    true = Similarity2D(1.003, 0.4, np.array([1000.0, -200.0]))
    m = true.apply(q) + rng.normal(0, 0.05, q.shape)
    bad = rng.choice(60, 8, replace=False)
    m[bad] += rng.uniform(5, 20, (8, 2))  # wrong matches: another tree metres away
    fit = fit_similarity(q, m)
    err = np.linalg.norm(fit.apply(q) - true.apply(q), axis=1)
    assert err.max() < 0.1
    plain = fit_similarity(q, m, huber_m=1e9, iterations=1)  # least squares, not robust
    assert np.linalg.norm(plain.apply(q) - true.apply(q), axis=1).max() > err.max()
    w = np.ones(60)
    w[bad] = 0.0
    assert fit_similarity(q, m, weights=w).n_inliers == 52
    with pytest.raises(ValueError):
        fit_similarity(q[:1], m[:1])
