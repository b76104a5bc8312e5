"""Proofs for the HSMM Viterbi kernel: brute force, a peer library (hmmlearn), properties."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.special import logsumexp

from treeloc.hsmm import hsmm_viterbi, log_survival, path_log_score, segments_from_states


def _random_model(
    rng, n_t, n_s, d_max, *, normalised=True, sparse=False, diagonal=False, holes=0.0
):
    """Random HSMM parameters in log space (seeded).

    ``holes`` is the fraction of ``log_obs`` entries set to ``-inf`` (a state impossible at a
    step), placed at random.
    """
    log_obs = rng.normal(0.0, 2.0, size=(n_t, n_s))
    if holes > 0:
        log_obs[rng.random((n_t, n_s)) < holes] = -np.inf
    trans = rng.dirichlet(np.ones(n_s - 1), size=n_s)
    full = np.zeros((n_s, n_s))
    for s in range(n_s):
        full[s, [r for r in range(n_s) if r != s]] = trans[s]
    with np.errstate(divide="ignore"):
        log_trans = np.log(full)
    if diagonal:
        log_trans[np.diag_indices(n_s)] = np.log(rng.uniform(0.01, 0.3, size=n_s))
    dur = rng.dirichlet(np.ones(d_max), size=n_s)
    if sparse:
        mask = rng.random((n_s, d_max)) < 0.3
        mask[:, 0] = False
        dur[mask] = 0.0
        dur /= dur.sum(axis=1, keepdims=True)
    with np.errstate(divide="ignore"):
        log_dur = np.log(dur)
    if not normalised:
        log_dur = log_dur + rng.normal(0, 1, size=log_dur.shape)
        log_trans = log_trans + rng.normal(0, 1, size=log_trans.shape)
    log_start = np.log(rng.dirichlet(np.ones(n_s)))
    return log_obs, log_trans, log_dur, log_start


def _brute_force(log_obs, log_trans, log_dur, log_start, censor_ends, segment_term=None):
    """Enumerate every segmentation; independent of the kernel and of path_log_score.

    ``segment_term(state, start, duration, censored)``, if given, adds a score per segment."""
    n_t, n_s = log_obs.shape
    d_max = log_dur.shape[1]
    surv = np.array([[logsumexp(log_dur[s, d:]) for d in range(d_max)] for s in range(n_s)])
    best_score, best_path = -np.inf, None
    for n_seg in range(1, n_t + 1):
        for durs in itertools.product(range(1, d_max + 1), repeat=n_seg):
            if sum(durs) != n_t:
                continue
            for sts in itertools.product(range(n_s), repeat=n_seg):
                score = log_start[sts[0]]
                t = 0
                for k, (s, d) in enumerate(zip(sts, durs, strict=True)):
                    if k > 0:
                        score += log_trans[sts[k - 1], s]
                    cens = censor_ends and (k == 0 or k == n_seg - 1)
                    score += surv[s, d - 1] if cens else log_dur[s, d - 1]
                    score += log_obs[t : t + d, s].sum()
                    if segment_term is not None:
                        score += segment_term(s, t, d, cens)
                    t += d
                if score > best_score:
                    best_score = score
                    best_path = np.repeat(sts, durs)
    return best_score, best_path


@pytest.mark.parametrize("censor_ends", [False, True])
@pytest.mark.parametrize("seed", range(32))
def test_brute_force_tiny(seed, censor_ends):
    rng = np.random.default_rng(seed)
    n_t = int(rng.integers(3, 8))
    n_s = int(rng.integers(2, 5))
    d_max = int(rng.integers(2, 5))
    variant = seed % 4
    # Seeds 16-31: -inf observation entries (impossible states at some steps).
    holes = 0.0 if seed < 16 else float(rng.choice([0.1, 0.25, 0.4]))
    params = _random_model(
        rng,
        n_t,
        n_s,
        d_max,
        sparse=variant == 1,
        diagonal=variant == 2,
        normalised=variant != 3,
        holes=holes,
    )
    ref_score, ref_path = _brute_force(*params, censor_ends)
    if not np.isfinite(ref_score):
        with pytest.raises(ValueError):
            hsmm_viterbi(*params, censor_ends=censor_ends)
        return
    path, score = hsmm_viterbi(*params, censor_ends=censor_ends)
    print(f"seed={seed} T={n_t} S={n_s} Dmax={d_max} holes={holes} score={score}")
    assert score == pytest.approx(ref_score, abs=1e-9)
    np.testing.assert_array_equal(path, ref_path)


@pytest.mark.parametrize("censor_ends", [False, True])
def test_isolated_minus_inf_observations(censor_ends):
    # State 0 is impossible at step 0, state 1 at step 4: the only feasible paths start in
    # state 1 and switch to state 0 in [1, 4]. A running sum of log_obs through the -inf
    # entries gives -inf - -inf = NaN for every later segment of those states.
    rng = np.random.default_rng(7)
    log_obs = rng.normal(0.0, 2.0, size=(8, 2))
    log_obs[0, 0] = -np.inf
    log_obs[4, 1] = -np.inf
    log_trans = np.array([[-np.inf, 0.0], [0.0, -np.inf]])
    log_dur = np.log(np.full((2, 4), 0.25))
    log_start = np.log([0.5, 0.5])
    ref_score, ref_path = _brute_force(log_obs, log_trans, log_dur, log_start, censor_ends)
    assert np.isfinite(ref_score)
    path, score = hsmm_viterbi(log_obs, log_trans, log_dur, log_start, censor_ends=censor_ends)
    print(f"censor_ends={censor_ends} score={score} brute force={ref_score}")
    assert score == pytest.approx(ref_score, abs=1e-9)
    np.testing.assert_array_equal(path, ref_path)
    assert path[0] == 1 and path[4] == 0


def test_infeasible_raises():
    log_obs = np.zeros((5, 2))
    log_trans = np.array([[-np.inf, 0.0], [0.0, -np.inf]])
    log_dur = np.where(np.array([[0, 0, 1], [0, 0, 1]]) > 0, 0.0, -np.inf)
    with pytest.raises(ValueError):
        hsmm_viterbi(log_obs, log_trans, log_dur, np.log([0.5, 0.5]), censor_ends=False)
    # With censoring the first and last segments can be cut short (e.g. 3 + 2): feasible,
    # and every interior segment still lasts exactly 3.
    path, _ = hsmm_viterbi(log_obs, log_trans, log_dur, np.log([0.5, 0.5]), censor_ends=True)
    start, end, _ = segments_from_states(path)
    assert len(start) >= 2
    assert np.all((end - start)[1:-1] == 3)


def test_log_survival():
    rng = np.random.default_rng(3)
    log_dur = np.log(rng.dirichlet(np.ones(6), size=3))
    log_dur[1, 4] = -np.inf
    ref = np.array([[logsumexp(row[d:]) for d in range(6)] for row in log_dur])
    np.testing.assert_allclose(log_survival(log_dur), ref, atol=1e-12)
    np.testing.assert_allclose(log_survival(log_dur)[[0, 2], 0], 0.0, atol=1e-12)


# --- hmmlearn oracle: the HSMM expanded into an ordinary HMM --------------------------------


def _expanded_hmm(log_obs, log_trans, log_dur, log_start, censor_ends):
    """An HMM equivalent to the HSMM, for hmmlearn.

    States: a first-segment block counting down the remaining duration ``F(s, r)``, a block
    for later segments counting elapsed duration ``M(s, e)`` (leaving with the hazard
    ``P(D = e) / P(D >= e)``, so a path cut by the end of data has weight ``P(D >= e)``: end
    censoring), and an absorbing END state entered after a completed last segment and seen at
    one extra time step (no censoring: the last segment must be complete).
    """
    n_t, n_s = log_obs.shape
    d = log_dur.shape[1]
    dur = np.exp(log_dur)
    surv = np.exp(log_survival(log_dur))
    trans = np.exp(log_trans)
    n = 2 * n_s * d + 1
    end = n - 1

    def f(s, r):
        return s * d + r - 1

    def m(s, e):
        return n_s * d + s * d + e - 1

    start = np.zeros(n)
    a = np.zeros((n, n))
    for s in range(n_s):
        for r in range(1, d + 1):
            start[f(s, r)] = np.exp(log_start[s]) * (
                surv[s, r - 1] if censor_ends else dur[s, r - 1]
            )
            if r >= 2:
                a[f(s, r), f(s, r - 1)] = 1.0
        for s2 in range(n_s):
            a[f(s, 1), m(s2, 1)] = trans[s, s2]
        if not censor_ends:
            a[f(s, 1), end] = 1.0
        for e in range(1, d + 1):
            hazard = dur[s, e - 1] / surv[s, e - 1]
            if e < d:
                a[m(s, e), m(s, e + 1)] = surv[s, e] / surv[s, e - 1]
            for s2 in range(n_s):
                a[m(s, e), m(s2, 1)] = hazard * trans[s, s2]
            if not censor_ends:
                a[m(s, e), end] = hazard
    a[end, end] = 1.0

    n_steps = n_t if censor_ends else n_t + 1
    frame = np.full((n_steps, n), -np.inf)
    for s in range(n_s):
        frame[:n_t, s * d : (s + 1) * d] = log_obs[:, s : s + 1]
        frame[:n_t, n_s * d + s * d : n_s * d + (s + 1) * d] = log_obs[:, s : s + 1]
    if not censor_ends:
        frame[n_t, end] = 0.0
    proj = np.concatenate([np.repeat(np.arange(n_s), d), np.repeat(np.arange(n_s), d), [-1]])
    return start, a, frame, proj


def _hmmlearn_decode(start, a, frame):
    from hmmlearn.base import BaseHMM

    class FixedFrameHMM(BaseHMM):
        """An HMM whose frame log-likelihoods are given, indexed by the observation value."""

        def _compute_log_likelihood(self, X):
            return frame[X[:, 0].astype(int)]

        def _check(self):
            # Row sums differ from 1 where END is reachable: the expanded model is a weighted
            # automaton; Viterbi does not need normalisation.
            pass

    model = FixedFrameHMM(n_components=len(start), init_params="", params="")
    model.startprob_ = start
    model.transmat_ = a
    x = np.arange(frame.shape[0]).reshape(-1, 1)
    score, path = model.decode(x, algorithm="viterbi")
    return score, path


@pytest.mark.parametrize("censor_ends", [False, True])
@pytest.mark.parametrize("seed", range(3))
def test_against_hmmlearn_long(seed, censor_ends):
    rng = np.random.default_rng(100 + seed)
    n_t = int(rng.integers(200, 401))
    n_s, d_max = 4, 40
    log_obs, log_trans, log_dur, log_start = _random_model(rng, n_t, n_s, d_max, sparse=seed == 1)
    # Realistic, peaked durations rather than flat Dirichlet ones.
    centres = rng.uniform(5, 35, size=n_s)
    g = -0.5 * ((np.arange(1, d_max + 1)[None, :] - centres[:, None]) / 4.0) ** 2
    log_dur = np.where(np.isfinite(log_dur), g, -np.inf)
    log_dur -= logsumexp(log_dur, axis=1, keepdims=True)
    path, score = hsmm_viterbi(log_obs, log_trans, log_dur, log_start, censor_ends=censor_ends)
    start, a, frame, proj = _expanded_hmm(log_obs, log_trans, log_dur, log_start, censor_ends)
    ref_score, ref_hidden = _hmmlearn_decode(start, a, frame)
    ref_path = proj[ref_hidden[:n_t]]
    print(f"seed={seed} T={n_t} score={score} hmmlearn={ref_score}")
    assert score == pytest.approx(ref_score, abs=1e-6)
    np.testing.assert_array_equal(path, ref_path)


# --- properties --------------------------------------------------------------------------


def _random_segmentation(rng, n_t, n_s, d_max, diagonal):
    """A random segmentation of ``T`` steps with durations in ``1..Dmax`` and, without
    self-transitions, consecutive states that differ: a path of finite duration and
    transition terms."""
    segs = []
    left = n_t
    while left > 0:
        d = int(rng.integers(1, min(d_max, left) + 1))
        choices = [s for s in range(n_s) if diagonal or not segs or s != segs[-1][0]]
        segs.append((int(rng.choice(choices)), d))
        left -= d
    return segs


def _local_perturbations(segs, n_s):
    """Segmentations one step from ``segs``: a boundary moved by one, or one segment's state
    changed."""
    out = []
    for k in range(len(segs) - 1):
        for shift in (-1, 1):
            alt = list(segs)
            alt[k] = (segs[k][0], segs[k][1] + shift)
            alt[k + 1] = (segs[k + 1][0], segs[k + 1][1] - shift)
            if alt[k][1] >= 1 and alt[k + 1][1] >= 1:
                out.append(alt)
    for k, (s, d) in enumerate(segs):
        for r in range(n_s):
            if r != s:
                out.append(segs[:k] + [(r, d)] + segs[k + 1 :])
    return out


@settings(max_examples=80, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    n_t=st.integers(1, 60),
    n_s=st.integers(2, 5),
    d_max=st.integers(1, 12),
    censor_ends=st.booleans(),
    diagonal=st.booleans(),
    holes=st.sampled_from([0.0, 0.05, 0.2]),
)
def test_path_rescored_equals_returned_score(seed, n_t, n_s, d_max, censor_ends, diagonal, holes):
    rng = np.random.default_rng(seed)
    params = _random_model(rng, n_t, n_s, d_max, diagonal=diagonal, holes=holes)
    try:
        path, score = hsmm_viterbi(*params, censor_ends=censor_ends)
    except ValueError:
        return
    start, end, state = segments_from_states(path)
    segs = [(int(s), int(e - b)) for b, e, s in zip(start, end, state, strict=True)]
    if not diagonal:
        # Without self-transitions the run-length segments are the decoded segments.
        rescored = path_log_score(segs, *params, censor_ends=censor_ends)
        assert rescored == pytest.approx(score, abs=1e-9)
        # The decoded path beats its neighbours (Viterbi optimality, locally) ...
        for alt in _local_perturbations(segs, n_s):
            assert path_log_score(alt, *params, censor_ends=censor_ends) <= score + 1e-9
    # ... and random segmentations, most of them of several segments.
    for _ in range(10):
        alt = _random_segmentation(rng, n_t, n_s, d_max, diagonal)
        alt_score = path_log_score(alt, *params, censor_ends=censor_ends)
        if holes == 0.0:
            # Every term of such a path is finite: the comparison is a real one.
            assert np.isfinite(alt_score)
        assert alt_score <= score + 1e-9


@pytest.mark.parametrize("seed", range(20))
def test_random_segmentations_have_several_segments(seed):
    rng = np.random.default_rng(seed)
    n_t, d_max = int(rng.integers(10, 60)), int(rng.integers(2, 12))
    segs = _random_segmentation(rng, n_t, 3, d_max, diagonal=False)
    assert sum(d for _, d in segs) == n_t
    assert len(segs) >= -(-n_t // d_max) >= 2
    assert all(1 <= d <= d_max for _, d in segs)
    assert all(a[0] != b[0] for a, b in zip(segs[:-1], segs[1:], strict=True))


@given(st.lists(st.integers(0, 3), min_size=0, max_size=50))
def test_segments_from_states_roundtrip(states):
    states = np.asarray(states, dtype=np.int64)
    start, end, state = segments_from_states(states)
    rebuilt = np.repeat(state, end - start) if len(state) else np.zeros(0, dtype=np.int64)
    np.testing.assert_array_equal(rebuilt, states)
    assert np.all(state[1:] != state[:-1])
    if len(states):
        assert start[0] == 0 and end[-1] == len(states)
        np.testing.assert_array_equal(start[1:], end[:-1])


def test_empty_sequence():
    path, score = hsmm_viterbi(
        np.zeros((0, 3)), np.zeros((3, 3)), np.zeros((3, 2)), np.zeros(3), censor_ends=True
    )
    assert path.shape == (0,) and score == 0.0


def test_bad_shapes():
    with pytest.raises(ValueError):
        hsmm_viterbi(np.zeros((4, 3)), np.zeros((2, 2)), np.zeros((3, 2)), np.zeros(3), True)
    with pytest.raises(ValueError):
        hsmm_viterbi(np.full((4, 3), np.nan), np.zeros((3, 3)), np.zeros((3, 2)), np.zeros(3), True)


def _brute_force_events(params, censor_ends, pos, states, log_none, log_extra, sd, floor):
    """Every segmentation scored with the event term written out from the module docstring."""

    def term(s, t, d, cens):
        if s not in states:
            return 0.0
        inside = [x for x in pos if t <= np.floor(x) < t + d]
        if len(inside) >= 2:
            return (len(inside) - 1) * log_extra
        if cens:
            return 0.0
        if not inside:
            return log_none[states.index(s)]
        z = (inside[0] - (t + 0.5 * d)) / sd
        return max(-0.5 * z * z, floor)

    return _brute_force(*params, censor_ends, segment_term=term)


@pytest.mark.parametrize("censor_ends", [False, True])
@pytest.mark.parametrize("seed", range(16))
def test_events_brute_force_tiny(seed, censor_ends):
    """The point-event segment term (one event near the middle expected): the kernel finds the
    enumeration's best path, and path_log_score rescores it to the same value."""
    from treeloc.hsmm import Events

    rng = np.random.default_rng(100 + seed)
    n_t = int(rng.integers(4, 8))
    n_s = int(rng.integers(2, 4))
    d_max = int(rng.integers(2, 5))
    params = _random_model(rng, n_t, n_s, d_max, diagonal=seed % 2 == 1)
    pos = rng.uniform(-0.5, n_t + 0.5, size=int(rng.integers(0, 4)))
    states = tuple(
        int(s) for s in rng.choice(n_s, size=int(rng.integers(1, n_s + 1)), replace=False)
    )
    # one log_none per state (the touching small tree's differs from the tree's)
    log_none = tuple(-1.5 - 2.0 * k for k in range(len(states)))
    term = dict(log_none=log_none, log_extra=-3.0, centre_std=0.8, centre_floor=-2.5)
    ev = Events(position=pos, states=states, **term)
    ref_score, ref_path = _brute_force_events(params, censor_ends, pos, states, *term.values())
    path, score = hsmm_viterbi(*params, censor_ends=censor_ends, events=ev)
    assert score == pytest.approx(ref_score, abs=1e-9)
    np.testing.assert_array_equal(path, ref_path)
    a, b, s = segments_from_states(path)
    if seed % 2 == 0:  # no self-transitions: runs are segments
        segs = [(int(k), int(y - x)) for x, y, k in zip(a, b, s, strict=True)]
        assert path_log_score(segs, *params, censor_ends, events=ev) == pytest.approx(score)
