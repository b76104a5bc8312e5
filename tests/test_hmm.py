"""HMM kernels: the band and jump operators against their dense forms, hmmlearn, brute force;
the sparse pruned filter step against the exact one; the checkpointed smoother against the
full tables."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from treeloc.hmm import (
    BandTransition,
    FilterWorkspace,
    JumpStep,
    MotionWeights,
    SparseJump,
    TransitionKind,
    backward,
    filter_step,
    forward,
    forward_backward,
    forward_backward_best,
    smooth,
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
@pytest.mark.parametrize("clamp", [False, True])
def test_dense_rows_sum_to_one_and_ops_agree(kind, clamp):
    row_starts = np.array([0, 1, 4, 12, 13, 20])  # includes rows of length 1
    op = BandTransition.from_motion(kind, row_starts, 26, MOTION)
    if clamp:
        op = op.with_clamped_ends()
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


@pytest.mark.parametrize("kind", KINDS)
def test_clamped_ends_structure(kind):
    """A clamped band keeps every move in its row: the moves past an end land on the end tree."""
    row_starts = np.array([0, 6, 14])
    n = 20
    spread = dense_from_operator(BandTransition.from_motion(kind, row_starts, n, MOTION))[1]
    clamped_op = BandTransition.from_motion(kind, row_starts, n, MOTION).with_clamped_ends()
    clamped = dense_from_operator(clamped_op)[1]
    nb = clamped_op.n_blocks
    bounds = np.append(row_starts, n)
    for b in range(nb):
        for r in range(row_starts.size):
            lo, hi = bounds[r], bounds[r + 1]
            rows = slice(b * n + lo, b * n + hi)
            cols = np.concatenate([np.arange(bb * n + lo, bb * n + hi) for bb in range(nb)])
            # all of a row's mass stays in the row (both blocks)
            np.testing.assert_allclose(clamped[rows][:, cols].sum(axis=1), 1.0, atol=1e-12)
            # the clamped matrix differs from the in-row part of the spread one only at the ends
            inner = [c for c in cols if (c % n) not in (lo, hi - 1)]
            np.testing.assert_allclose(clamped[rows][:, inner], spread[rows][:, inner], atol=1e-15)
    assert not clamped_op.overhang.any()
    # the backward pass agrees with the prediction
    by_cols = dense_from_operator(clamped_op)[0]
    np.testing.assert_allclose(by_cols, clamped, atol=1e-15)
    alpha = np.random.default_rng(1).dirichlet(np.ones(clamped_op.n_states))
    support = np.flatnonzero(alpha > np.median(alpha))
    a2 = np.zeros_like(alpha)
    a2[support] = alpha[support]
    np.testing.assert_allclose(clamped_op.predict_sparse(a2, support), clamped.T @ a2, atol=1e-15)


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


# --- jumps, the sparse filter step, checkpointed smoothing ------------------------------------


def random_jump(
    op: BandTransition, seed: int, density: float = 0.2, entry_share: float | None = None
) -> SparseJump:
    """A random jump: each source keeps a random share (some none) on a few random targets;
    with ``entry_share`` f, within 1 - f (and exactly f of each source goes to the entries)."""
    rng = np.random.default_rng(seed)
    s = op.n_states
    j = np.where(rng.random((s, s)) < density, rng.random((s, s)), 0.0)
    j[rng.random(s) < 0.2] = 0.0  # sources with no target: all to the entries
    tot = j.sum(axis=1, keepdims=True)
    keep = rng.uniform(0.3, 1.0, size=(s, 1)) * (1.0 - (entry_share or 0.0))
    j = np.divide(j, tot, out=np.zeros_like(j), where=tot > 0) * keep
    return SparseJump.from_dense(j, entry_share)


def dense_oracle(start, lik, mats):
    """Forward-backward with explicit per-step (S, S) matrices (mats[t] into step t)."""
    t_len, s = lik.shape
    alpha = np.zeros((t_len, s))
    c = np.zeros(t_len)
    a = start * lik[0]
    c[0] = a.sum()
    alpha[0] = a / c[0]
    for t in range(1, t_len):
        a = (mats[t].T @ alpha[t - 1]) * lik[t]
        c[t] = a.sum()
        alpha[t] = a / c[t]
    beta = np.ones((t_len, s))
    for t in range(t_len - 2, -1, -1):
        beta[t] = mats[t + 1] @ (lik[t + 1] * beta[t + 1]) / c[t + 1]
    return alpha * beta, float(np.log(c).sum()), alpha


def jump_problem(kind, seed, t_len=30, clamp=False, entry_share=None):
    op, start, loglik = random_problem(kind, seed, t_len=t_len)
    if clamp:
        op = op.with_clamped_ends()
    lik = np.exp(loglik - loglik.max(axis=1, keepdims=True))
    rng = np.random.default_rng(seed + 100)
    jumps = [
        random_jump(op, seed * 31 + t, entry_share=entry_share)
        if t > 0 and rng.random() < 0.3
        else None
        for t in range(t_len)
    ]
    a_band = dense_from_operator(op)[1]
    mats = [
        a_band if j is None else dense_from_operator(JumpStep(j, op.entries, op.n_states))[1]
        for j in jumps
    ]
    return op, start, lik, jumps, mats


@pytest.mark.parametrize("kind", KINDS)
def test_jump_step_is_stochastic_and_ops_agree(kind):
    op, _, _ = random_problem(kind, 12)
    js = JumpStep(random_jump(op, 12), op.entries, op.n_states)
    by_cols, by_rows = dense_from_operator(js)
    np.testing.assert_allclose(by_cols, by_rows, atol=1e-15)
    np.testing.assert_allclose(by_rows.sum(axis=1), 1.0, atol=1e-12)
    assert np.all(by_rows >= 0)
    # a source with no jump target sends everything evenly to the entries
    j = js.jump
    empty = np.flatnonzero(np.diff(j.indptr) == 0)
    assert empty.size
    row = by_rows[empty[0]]
    np.testing.assert_allclose(
        row[op.entries], 1.0 / op.entries.size * np.bincount(op.entries)[op.entries]
    )


@pytest.mark.parametrize("kind", KINDS)
def test_jump_with_entry_share_is_its_weights_plus_a_fixed_floor(kind):
    """``entry_share`` f: each source sends its weights to their targets and exactly f evenly
    to the entries (the rest is lost), by the operator's columns and rows alike."""
    op, _, _ = random_problem(kind, 13)
    f = 0.01
    jump = random_jump(op, 13, entry_share=f)
    js = JumpStep(jump, op.entries, op.n_states)
    by_cols, by_rows = dense_from_operator(js)
    j = np.zeros((op.n_states, op.n_states))
    src = np.repeat(np.arange(op.n_states), np.diff(jump.indptr))
    np.add.at(j, (src, jump.targets), jump.weights_)
    expect = j.copy()
    np.add.at(expect, (slice(None), op.entries), f / op.entries.size)
    np.testing.assert_allclose(by_rows, expect, atol=1e-15)
    np.testing.assert_allclose(by_cols, expect, atol=1e-15)
    assert np.all(by_rows.sum(axis=1) < 1.0)  # sub-stochastic: keep < 1 - f for every source
    empty = np.flatnonzero(np.diff(jump.indptr) == 0)
    np.testing.assert_allclose(by_rows[empty].sum(axis=1), f)  # no target: only the floor
    with pytest.raises(ValueError, match="entry_share"):
        SparseJump.from_dense(j, entry_share=0.9)


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("clamp", [False, True])
@pytest.mark.parametrize("entry_share", [None, 0.01])
def test_forward_backward_with_jumps_equals_dense_oracle(kind, clamp, entry_share):
    op, start, lik, jumps, mats = jump_problem(kind, 4, clamp=clamp, entry_share=entry_share)
    post, ll, alpha_ref = dense_oracle(start, lik, mats)
    p2, l2 = forward_backward(start, lik, op, jumps)
    np.testing.assert_allclose(p2, post, atol=1e-12)
    assert l2 == pytest.approx(ll, abs=1e-10)
    alpha, _ = forward(start, lik, op, jumps)
    np.testing.assert_allclose(alpha, alpha_ref, atol=1e-12)


def test_brute_force_with_a_jump():
    # N = 5 (two rows), T = 4, a jump into step 2: sum over all paths
    row_starts = np.array([0, 2])
    op = BandTransition.from_motion("directed", row_starts, 5, MOTION)
    jump = random_jump(op, 3, density=0.5)
    jumps = [None, None, jump, None]
    mats = [dense_from_operator(op)[1]] * 4
    mats[2] = dense_from_operator(JumpStep(jump, op.entries, 5))[1]
    rng = np.random.default_rng(13)
    start = rng.dirichlet(np.ones(5))
    lik = rng.uniform(0.01, 1.0, size=(4, 5))
    joint = np.zeros((4, 5))
    total = 0.0
    for path in itertools.product(range(5), repeat=4):
        p = start[path[0]] * lik[0, path[0]]
        for t in range(1, 4):
            p *= mats[t][path[t - 1], path[t]] * lik[t, path[t]]
        total += p
        for t, s in enumerate(path):
            joint[t, s] += p
    post, ll = forward_backward(start, lik, op, jumps)
    np.testing.assert_allclose(post, joint / total, atol=1e-13)
    assert ll == pytest.approx(np.log(total), abs=1e-12)


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("every", [1, 2, 3, 7, None, 100])
@pytest.mark.parametrize("with_jumps", [False, True])
def test_checkpointed_smoother_equals_full_table(kind, every, with_jumps):
    op, start, lik, jumps, _ = jump_problem(kind, 6, t_len=23)
    jumps = jumps if with_jumps else None
    ref, ll_ref = forward_backward(start, lik, op, jumps)
    got = np.full_like(ref, np.nan)
    order = []

    def visit(t, post):
        got[t] = post
        order.append(t)

    ll = smooth(start, lambda t: lik[t], lik.shape[0], op, visit, jumps, every)
    assert order == list(range(lik.shape[0] - 1, -1, -1))
    np.testing.assert_allclose(got, ref, atol=1e-10, rtol=0)
    assert ll == pytest.approx(ll_ref, abs=1e-10)
    res = forward_backward_best(
        start, lambda t: lik[t], lik.shape[0], op, jumps=jumps, checkpoint_every=every
    )
    np.testing.assert_array_equal(res.best, ref.argmax(axis=1))


def test_smoother_memory_is_sqrt_of_steps():
    """The smoother's peak allocation is O(sqrt(T) S), far below the (T, S) table."""
    import tracemalloc

    rng = np.random.default_rng(2)
    lengths = rng.integers(20, 60, size=60)
    row_starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    op = BandTransition.from_motion("mirrored", row_starts, int(lengths.sum()), MOTION)
    t_len, n_s = 200, op.n_states
    lik = rng.uniform(0.01, 1.0, size=(t_len, n_s))
    start = np.full(n_s, 1.0 / n_s)
    table = t_len * n_s * 8
    tracemalloc.start()
    smooth(start, lambda t: lik[t], t_len, op, lambda t, post: None)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    k = int(np.ceil(np.sqrt(t_len / 2)))
    print(f"T={t_len} S={n_s} k={k}: peak {peak / 1e6:.2f} MB, (T, S) table {table / 1e6:.2f} MB")
    assert peak <= (t_len / k + 2 * k + 8) * n_s * 8
    assert peak < 0.3 * table


@pytest.fixture
def always_sparse(monkeypatch):
    """Steps stay sparse whatever their support (the small problems here are dense)."""
    import treeloc.hmm

    monkeypatch.setattr(treeloc.hmm, "DENSE_ABOVE", 1.0)


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("clamp", [False, True])
@pytest.mark.parametrize("entry_share", [None, 0.01])
def test_sparse_step_equals_dense_step(kind, clamp, entry_share, always_sparse):
    # a negligible budget makes every step sparse but drops nothing of consequence
    op, start, lik, jumps, _ = jump_problem(kind, 8, clamp=clamp, entry_share=entry_share)
    alpha, _ = forward(start, lik, op, jumps)
    ws = FilterWorkspace(op.n_states)
    step = None
    n_sparse = 0
    for t in range(lik.shape[0]):
        row = lik[t]
        step = filter_step(
            step,
            start,
            op,
            lambda s, r=row: r if s is None else r[s],
            prune_mass=1e-300,
            t=t,
            jump=jumps[t] if t else None,
            workspace=ws,
        )
        n_sparse += step.support is not None
        np.testing.assert_allclose(step.alpha, alpha[t], atol=1e-13)
    assert n_sparse == lik.shape[0]
    assert not ws.acc.any() and not ws.mark.any()  # the accumulator is left clean


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("prune_mass", [1e-6, 1e-3, 0.05])
def test_pruned_step_within_its_bound(kind, prune_mass, always_sparse):
    """Each pruned step is within tv_bound of the exact update of the same prior."""
    op, start, lik, jumps, _ = jump_problem(kind, 9, t_len=40)
    # concentrate the likelihoods so that pruning has something to drop
    lik = lik**6
    ws = FilterWorkspace(op.n_states)
    step = None
    dropped_any = False
    for t in range(lik.shape[0]):
        row = lik[t]
        emis = lambda s, r=row: r if s is None else r[s]  # noqa: E731
        jump = jumps[t] if t else None
        exact = filter_step(step, start, op, emis, t=t, jump=jump)
        step = filter_step(
            step, start, op, emis, prune_mass=prune_mass, t=t, jump=jump, workspace=ws
        )
        tv = 0.5 * np.abs(step.alpha - exact.alpha).sum()
        assert step.tv_bound <= prune_mass * (1 + 1e-12)
        assert tv <= step.tv_bound + 1e-12
        dropped_any |= step.tv_bound > 0
    assert dropped_any


@pytest.mark.parametrize("seed", range(5))
def test_bucket_order_groups_by_binary_exponent(seed):
    from treeloc.hmm import _bucket_order

    rng = np.random.default_rng(seed)
    vals = np.exp(rng.uniform(-60, 0, size=500))
    vals[:3] = [0.5, 0.25, 1e-300]
    order, starts, sums = _bucket_order(vals)
    assert sorted(order.tolist()) == list(range(vals.size))
    assert starts[0] == 0 and starts[-1] == vals.size and np.all(np.diff(starts) > 0)
    expo = np.frexp(vals)[1]
    for g in range(sums.size):
        grp = order[starts[g] : starts[g + 1]]
        assert np.unique(expo[grp]).size == 1  # one binary exponent per group
        assert sums[g] == pytest.approx(vals[grp].sum(), rel=1e-12)
        if g:
            assert expo[grp[0]] < expo[order[starts[g - 1]]]  # largest group first


def test_allowed_range_with_pending_spread(always_sparse):
    # known gear in the mirrored model: the pending row-end spread lands on allowed entries only
    op, start, loglik = random_problem("mirrored", 10)
    lik = np.exp(loglik - loglik.max(axis=1, keepdims=True))
    n = op.n_trees
    ws = FilterWorkspace(op.n_states)
    step_p = step_e = None
    for t in range(lik.shape[0]):
        row = lik[t]
        emis = lambda s, r=row: r if s is None else r[s]  # noqa: E731
        allowed = (0, n) if (t // 7) % 2 == 0 else (n, 2 * n)
        step_e = filter_step(step_e, start, op, emis, allowed=allowed, t=t)
        step_p = filter_step(
            step_p, start, op, emis, allowed=allowed, prune_mass=1e-300, t=t, workspace=ws
        )
        np.testing.assert_allclose(step_p.alpha, step_e.alpha, atol=1e-13)
        assert step_p.alpha[: allowed[0]].sum() == 0 and step_p.alpha[allowed[1] :].sum() == 0


def floor_jump(op: BandTransition, floor: float, ahead: int) -> SparseJump:
    """A turn-like jump: each source sends ``1 - floor`` to the first tree of the row ``ahead``
    rows on, the rest (the floor) evenly to the entries."""
    s = op.n_states
    row = op.row_of[np.arange(s) % op.n_trees]
    n_rows = op.row_bounds.size - 1
    j = np.zeros((s, s))
    j[np.arange(s), op.row_bounds[(row + ahead) % n_rows]] = 1.0 - floor
    return SparseJump.from_dense(j)


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("wrong", [False, True])
def test_heavy_floor_is_evaluated_in_one_call_and_pruned_within_bound(kind, wrong, always_sparse):
    """A floor too heavy to drop unseen (1e-3 against prune_mass 1e-6): the entries' emissions
    come from ``entry_emission`` in one call, each step stays within its bound of the exact
    update of the same prior, only the entries the observation fits become states, and a turn
    whose odometry points two rows too far is recovered through the floor, as by the exact
    filter."""
    op, _, _ = random_problem(kind, 21, n_rows=12, t_len=40)
    band = op.with_clamped_ends()
    n_s, t_len = op.n_states, 40
    rng = np.random.default_rng(21)
    turns = set(range(4, t_len, 6))
    # the true track: +1 per step in its row (clamped at the end), the next row at a turn
    track = np.zeros(t_len, dtype=np.int64)
    for t in range(1, t_len):
        i = track[t - 1]
        r = op.row_of[i]
        if t in turns:
            track[t] = op.row_bounds[(r + 1) % (op.row_bounds.size - 1)]
        else:
            track[t] = min(i + 1, op.row_bounds[r + 1] - 1)
    lik = np.full((t_len, n_s), 1e-4)
    lik[:, op.entries] = rng.uniform(1e-6, 1e-3, size=(t_len, op.entries.size))
    lik[np.arange(t_len), track] = 1.0
    start = np.zeros(n_s)
    start[op.row_bounds[:-1]] = 1.0 / (op.row_bounds.size - 1)
    calls = []

    def entry_emission(a, b, row):
        calls.append(b - a)
        return row[op.entries[a:b]]

    ws = FilterWorkspace(n_s)
    step = exact = None
    for t in range(t_len):
        row = lik[t]
        emis = lambda s, r=row: r if s is None else r[s]  # noqa: E731
        jump = floor_jump(op, 1e-3, 3 if wrong and t == 10 else 1) if t in turns else None
        same_prior = filter_step(step, start, band, emis, t=t, jump=jump)
        exact = filter_step(exact, start, band, emis, t=t, jump=jump)
        n_calls = len(calls)
        step = filter_step(
            step,
            start,
            band,
            emis,
            prune_mass=1e-6,
            t=t,
            jump=jump,
            workspace=ws,
            entry_emission=lambda a, b, r=row: entry_emission(a, b, r),
        )
        tv = 0.5 * np.abs(step.alpha - same_prior.alpha).sum()
        assert step.tv_bound <= 1e-6 * (1 + 1e-12)
        assert tv <= step.tv_bound + 1e-12
        if t in turns:
            assert len(calls) == n_calls + 1  # the floor: one call over the entries
            assert step.support is not None
            fits = np.isin(op.entries, step.support).sum()
            if wrong and t == 10:  # surprised: every entry the observation does not rule out
                assert fits == op.entries.size
            else:  # the entries the observation rules out are not states
                assert fits < op.entries.size / 2
        if t >= 12 or t < 10:
            assert int(np.argmax(exact.alpha)) == track[t]
            assert int(np.argmax(step.alpha)) == track[t]
        assert 0.5 * np.abs(step.alpha - exact.alpha).sum() <= 1e-4
    assert not ws.acc.any() and not ws.mark.any()
