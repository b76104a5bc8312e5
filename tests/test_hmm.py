"""HMM kernels: the band operator against its dense form, hmmlearn, and brute force."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from treeloc.hmm import (
    BandTransition,
    MotionWeights,
    TransitionKind,
    backward,
    forward,
    forward_backward,
    forward_backward_best,
)

KINDS = list(TransitionKind)
MOTION = MotionWeights(p_self=0.1, p_next=0.7, p_skip=0.2, skip_decay=0.5, max_skip=3, p_turn=0.05)


def dense_from_operator(op: BandTransition) -> tuple[np.ndarray, np.ndarray]:
    """Dense A built by applying the operator to unit vectors (test only).

    Returns A from ``A e_j`` (columns, backward op) and from ``A^T e_i`` (rows, predict op).
    """
    s = op.n_states
    eye = np.eye(s)
    by_cols = np.stack([op.backward(eye[j]) for j in range(s)], axis=1)
    by_rows = np.stack([op.predict(eye[i]) for i in range(s)], axis=0)
    return by_cols, by_rows


class DenseOp:
    def __init__(self, a: np.ndarray) -> None:
        self.a = a
        self.n_states = a.shape[0]

    def predict(self, alpha):
        return self.a.T @ alpha

    def backward(self, beta):
        return self.a @ beta


@pytest.mark.parametrize("kind", KINDS)
def test_dense_rows_sum_to_one_and_ops_agree(kind):
    row_starts = np.array([0, 1, 4, 12, 13, 20])  # includes rows of length 1
    op = BandTransition.from_motion(kind, row_starts, 26, MOTION)
    by_cols, by_rows = dense_from_operator(op)
    np.testing.assert_allclose(by_cols, by_rows, atol=1e-15)
    np.testing.assert_allclose(by_rows.sum(axis=1), 1.0, atol=1e-12)
    assert np.all(by_rows >= 0)


def test_directed_structure():
    row_starts = np.array([0, 10])
    m = MotionWeights(p_self=0.1, p_next=0.7, p_skip=0.2, skip_decay=0.5, max_skip=3)
    a = dense_from_operator(BandTransition.from_motion("directed", row_starts, 20, m))[1]
    band = m.band()
    # mid-row: exactly the band, nothing behind, nothing to other rows
    np.testing.assert_allclose(a[3, 3:7], band)
    assert a[3, :3].sum() == 0 and a[3, 7:].sum() == 0
    # two from the end of row 0 (position 8): skips 2, 3 overhang -> spread over both row starts
    over = band[2] + band[3]
    np.testing.assert_allclose(a[8, 8:10], band[:2])
    assert a[8, 0] == pytest.approx(over / 2)
    assert a[8, 10] == pytest.approx(over / 2)
    # undirected: mirrored band, overhang to 4 entries (both ends of both rows)
    u = dense_from_operator(BandTransition.from_motion("undirected", row_starts, 20, m))[1]
    np.testing.assert_allclose(u[5, 5:9], [band[0], *(band[1:] / 2)])
    np.testing.assert_allclose(u[5, 2:5], band[1:][::-1] / 2)
    ent = [0, 9, 10, 19]
    # from position 0: moves to -1..-3 overhang
    np.testing.assert_allclose(u[0, ent[2:]], band[1:].sum() / 2 / 4)


def test_mirrored_structure():
    row_starts = np.array([0, 6])
    m = MotionWeights(p_self=0.1, p_next=0.7, p_skip=0.2, skip_decay=0.5, max_skip=2, p_turn=0.0)
    a = dense_from_operator(BandTransition.from_motion("mirrored", row_starts, 12, m))[1]
    band = m.band()
    # backward block state of tree 4 moves to trees 4, 3, 2 (states 16, 15, 14)
    np.testing.assert_allclose(a[12 + 4, [16, 15, 14]], band)
    # no crossing between blocks without turning
    assert a[:12, 12:].sum() == pytest.approx(a[:12, [12 + 5, 12 + 11]].sum())


def random_problem(kind, seed, n_rows=4, t_len=50):
    rng = np.random.default_rng(seed)
    lengths = rng.integers(6, 15, size=n_rows)
    row_starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    n = int(lengths.sum())
    op = BandTransition.from_motion(kind, row_starts, n, MOTION)
    s = op.n_states
    start = rng.dirichlet(np.ones(s))
    loglik = rng.normal(0, 2.0, size=(t_len, s))
    return op, start, loglik


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("seed", [0, 1])
def test_forward_backward_equals_hmmlearn(kind, seed):
    from hmmlearn.base import BaseHMM

    op, start, loglik = random_problem(kind, seed)
    a_dense = dense_from_operator(op)[1]

    class TableHMM(BaseHMM):
        def _compute_log_likelihood(self, X):
            return loglik[X[:, 0].astype(int)]

        def _get_n_fit_scalars_per_param(self):
            return {}

    for impl in ("scaling", "log"):
        h = TableHMM(n_components=op.n_states, init_params="", params="", implementation=impl)
        h.startprob_ = start
        h.transmat_ = a_dense
        h.n_features = 1
        x = np.arange(loglik.shape[0]).reshape(-1, 1)
        ref_ll, ref_post = h.score_samples(x)
        offset = loglik.max(axis=1, keepdims=True)
        post, ll = forward_backward(start, np.exp(loglik - offset), op)
        ll += float(offset.sum())
        print(f"seed={seed} kind={kind} impl={impl} ll={ll} ref={ref_ll}")
        np.testing.assert_allclose(post, ref_post, atol=1e-8, rtol=0)
        assert ll == pytest.approx(ref_ll, abs=1e-8, rel=1e-10)
        np.testing.assert_allclose(post.sum(axis=1), 1.0, atol=1e-10)


@pytest.mark.parametrize("kind", KINDS)
def test_streaming_best_equals_full(kind):
    op, start, loglik = random_problem(kind, 3)
    lik = np.exp(loglik - loglik.max(axis=1, keepdims=True))
    post, ll = forward_backward(start, lik, op)
    res = forward_backward_best(start, lambda t: lik[t], lik.shape[0], op)
    np.testing.assert_array_equal(res.best, post.argmax(axis=1))
    np.testing.assert_array_equal(res.best_state, post.argmax(axis=1))
    np.testing.assert_allclose(res.probability, post.max(axis=1), atol=1e-12)
    assert res.log_likelihood == pytest.approx(ll, abs=1e-9)


def test_brute_force_tiny():
    # N = 5 (two rows), T = 4: sum over all 5^4 paths
    row_starts = np.array([0, 2])
    op = BandTransition.from_motion("undirected", row_starts, 5, MOTION)
    a = dense_from_operator(op)[1]
    rng = np.random.default_rng(11)
    start = rng.dirichlet(np.ones(5))
    lik = rng.uniform(0.01, 1.0, size=(4, 5))
    joint = np.zeros((4, 5))
    total = 0.0
    for path in itertools.product(range(5), repeat=4):
        p = start[path[0]] * lik[0, path[0]]
        for t in range(1, 4):
            p *= a[path[t - 1], path[t]] * lik[t, path[t]]
        total += p
        for t, s in enumerate(path):
            joint[t, s] += p
    post, ll = forward_backward(start, lik, op)
    np.testing.assert_allclose(post, joint / total, atol=1e-13)
    assert ll == pytest.approx(np.log(total), abs=1e-12)
    # filtering = brute force over prefixes
    alpha, _ = forward(start, lik, op)
    for t in range(4):
        filt = np.zeros(5)
        for path in itertools.product(range(5), repeat=t + 1):
            p = start[path[0]] * lik[0, path[0]]
            for u in range(1, t + 1):
                p *= a[path[u - 1], path[u]] * lik[u, path[u]]
            filt[path[-1]] += p
        np.testing.assert_allclose(alpha[t], filt / filt.sum(), atol=1e-13)


def test_long_sequence_stable():
    # thousands of steps with tiny likelihoods: scaling keeps everything finite
    op, start, _ = random_problem("directed", 5, n_rows=3, t_len=2)
    rng = np.random.default_rng(5)
    lik = rng.uniform(1e-30, 1e-25, size=(3000, op.n_states))
    alpha, log_scale = forward(start, lik, op)
    assert np.all(np.isfinite(alpha)) and np.all(np.isfinite(log_scale))
    beta = backward(lik, op, log_scale)
    post = alpha * beta
    np.testing.assert_allclose(post.sum(axis=1), 1.0, atol=1e-9)


def test_zero_mass_raises():
    op = BandTransition.from_motion("directed", np.array([0]), 4, MOTION)
    with pytest.raises(FloatingPointError):
        forward(np.full(4, 0.25), np.zeros((2, 4)), op)


def test_dense_op_duck_type():
    op, start, loglik = random_problem("undirected", 8, t_len=10)
    lik = np.exp(loglik)
    p1, l1 = forward_backward(start, lik, op)
    p2, l2 = forward_backward(start, lik, DenseOp(dense_from_operator(op)[1]))
    np.testing.assert_allclose(p1, p2, atol=1e-12)
    assert l1 == pytest.approx(l2)


def test_bad_inputs():
    with pytest.raises(ValueError):
        BandTransition.from_motion("directed", np.array([1, 3]), 5, MOTION)
    with pytest.raises(ValueError):
        BandTransition.from_motion("directed", np.array([0, 5]), 5, MOTION)
    with pytest.raises(ValueError):
        MotionWeights(max_skip=0).band()


@pytest.mark.parametrize("kind", KINDS)
def test_predict_sparse_equals_dense(kind):
    op, _, _ = random_problem(kind, 9)
    rng = np.random.default_rng(9)
    alpha = np.zeros(op.n_states)
    support = np.sort(rng.choice(op.n_states, size=op.n_states // 3, replace=False))
    alpha[support] = rng.uniform(size=support.size)
    np.testing.assert_allclose(op.predict_sparse(alpha, support), op.predict(alpha), atol=1e-15)
