"""HMM kernels over map trees: a sparse band transition operator and scaled forward / backward.

Plain kernels, separate from the model that feeds them (like hmmlearn): they take a start
distribution, per-step emission likelihoods and a transition operator, and know nothing of
trees or signatures. The map model is in :mod:`treeloc.localise`.

Transition operator (paper 3.3, Eq. 3-4 are lost from our copy; this is the form we use)
----------------------------------------------------------------------------------------
States are grouped in ``B`` blocks of ``N`` trees (B = 1 for the directed and undirected
models, B = 2 for the mirrored one: block 0 = tree seen driving forwards, block 1 = driving
backwards); state ``s = b * N + i``. Trees are in rows, each row a contiguous run of tree
indices in scanning order. For a source state ``(b, i)`` in row ``[lo, hi)``::

    A[(b, i), (b', i + k)] = W[b, b', k]          if lo <= i + k < hi,  k in [-K, K]
    A[(b, i), e]          += o(b, i) / |E|         for every entry state e in E
    o(b, i) = sum_{b', k : i + k outside [lo, hi)} W[b, b', k]   (the row-end overhang)

with ``sum_{b', k} W[b, b', k] = 1`` so every row of A sums to 1. The overhang term is
rank-one (``o`` times the uniform distribution over entries), so A is never materialised:
``A^T alpha`` (predict) and ``A beta`` (backward) are O(S (2K+1)) numba kernels with O(S)
memory. The weight builders below give the band:

* directed:   W[k] = p_self (k=0), p_next (k=1), p_skip * r^(k-2) / Z (k=2..K), Z = sum r^(m-2);
* undirected: W[0] = p_self, W[+-1] = p_next / 2, W[+-k] = p_skip r^(k-2) / (2 Z);
* mirrored:   forward block moves +k with the directed W, backward block moves -k; with
  probability p_turn the vehicle turns round: ``W[0, 1, -k] = W[1, 0, +k] = p_turn W[k]`` and
  the in-block weights are scaled by ``1 - p_turn``.

(p_self, p_next, p_skip are normalised to sum to 1.) Entries E: directed = first tree of
every row; undirected = first and last tree of every row; mirrored = first tree of every row
in the forward block and last tree of every row in the backward block.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from enum import StrEnum
from typing import Protocol

import numba
import numpy as np

from treeloc._kernels import sized_kernel

__all__ = [
    "BandTransition",
    "MotionWeights",
    "TransitionKind",
    "TransitionOperator",
    "backward",
    "forward",
    "forward_backward",
    "forward_backward_best",
    "filter_step",
    "FilterStep",
    "SmoothedBest",
]


class TransitionKind(StrEnum):
    """Form of the band (see the module docstring)."""

    DIRECTED = "directed"
    UNDIRECTED = "undirected"
    MIRRORED = "mirrored"


@dataclass(frozen=True)
class MotionWeights:
    """Motion probabilities of one step (one observed tree).

    Parameters
    ----------
    p_self : float
        Stay on the same tree (a tree split in two by segmentation).
    p_next : float
        Move to the adjacent tree.
    p_skip : float
        Total probability of skipping to a tree 2..max_skip ahead (missed or merged trees).
    skip_decay : float
        Geometric ratio r between successive skip lengths.
    max_skip : int
        K, the longest move in trees (>= 1).
    p_turn : float
        Mirrored model only: probability of reversing direction at a step.
    """

    p_self: float = 0.05
    p_next: float = 0.85
    p_skip: float = 0.10
    skip_decay: float = 0.3
    max_skip: int = 4
    p_turn: float = 0.0

    def band(self) -> np.ndarray:
        """(K+1,) directed weights for moves 0..K, summing to 1."""
        k = int(self.max_skip)
        if k < 1:
            raise ValueError("max_skip must be >= 1")
        if min(self.p_self, self.p_next, self.p_skip, self.skip_decay) < 0:
            raise ValueError("motion probabilities must be >= 0")
        w = np.zeros(k + 1)
        w[0] = self.p_self
        w[1] = self.p_next
        if k >= 2:
            geo = self.skip_decay ** np.arange(k - 1, dtype=np.float64)
            w[2:] = self.p_skip * geo / geo.sum()
        total = w.sum()
        if total <= 0:
            raise ValueError("motion probabilities sum to zero")
        return w / total


class TransitionOperator(Protocol):
    """What the kernels need of a transition matrix A (S x S, rows sum to 1)."""

    @property
    def n_states(self) -> int: ...

    def predict(self, alpha: np.ndarray) -> np.ndarray:
        """``A^T alpha``: (S,) -> (S,)."""
        ...

    def backward(self, beta: np.ndarray) -> np.ndarray:
        """``A beta``: (S,) -> (S,)."""
        ...


@dataclass(frozen=True)
class BandTransition:
    """Sparse banded transition operator with a rank-one row-end term (module docstring).

    Parameters
    ----------
    n_trees : int
        N, trees per block.
    row_bounds : (R+1,) int64
        Row r holds trees ``row_bounds[r]:row_bounds[r+1]``; 0 first, N last.
    row_of : (N,) int32
        Row index of every tree.
    weights : (B, B, 2K+1) float64
        ``weights[b, b2, k + K]`` = probability of moving from block b to block b2 by k trees.
    entries : (E,) int64
        Entry states (indices in [0, B*N)); overhang mass is spread evenly over them.
    overhang : (B*N,) float64
        Row-end overhang mass of every state.
    """

    n_trees: int
    row_bounds: np.ndarray
    row_of: np.ndarray
    weights: np.ndarray
    entries: np.ndarray
    overhang: np.ndarray

    @property
    def n_blocks(self) -> int:
        """B, number of blocks (1 or 2)."""
        return int(self.weights.shape[0])

    @property
    def n_states(self) -> int:
        """S = B * N."""
        return self.n_blocks * self.n_trees

    @property
    def max_skip(self) -> int:
        """K."""
        return (self.weights.shape[2] - 1) // 2

    @classmethod
    def build(
        cls, row_starts: np.ndarray, n_trees: int, weights: np.ndarray, entries: np.ndarray
    ) -> BandTransition:
        """General constructor.

        Parameters
        ----------
        row_starts : (R,) int
            Index of each row's first tree, strictly increasing, ``row_starts[0] == 0``.
        n_trees : int
            N.
        weights : (B, B, 2K+1) float
            Band weights; ``weights[b].sum() == 1`` for each b.
        entries : (E,) int
            Entry states.
        """
        bounds = _row_bounds(row_starts, n_trees)
        w = np.ascontiguousarray(weights, dtype=np.float64)
        if w.ndim != 3 or w.shape[0] != w.shape[1] or w.shape[2] % 2 != 1:
            raise ValueError("weights must be (B, B, 2K+1)")
        if np.any(w < 0) or not np.allclose(w.sum(axis=(1, 2)), 1.0, atol=1e-12):
            raise ValueError("weights must be >= 0 and sum to 1 per source block")
        ent = np.ascontiguousarray(entries, dtype=np.int64)
        if ent.size == 0 or ent.min() < 0 or ent.max() >= w.shape[0] * n_trees:
            raise ValueError("entries must be a non-empty set of valid states")
        row_of = np.repeat(np.arange(bounds.size - 1, dtype=np.int32), np.diff(bounds))
        over = _overhang.sized(w.shape[0] * n_trees)(w, bounds, row_of, n_trees)
        return cls(int(n_trees), bounds, row_of, w, ent, over)

    @classmethod
    def from_motion(
        cls,
        kind: TransitionKind,
        row_starts: np.ndarray,
        n_trees: int,
        motion: MotionWeights,
    ) -> BandTransition:
        """The directed / undirected / mirrored band of the module docstring."""
        kind = TransitionKind(kind)
        band = motion.band()
        k = band.size - 1
        bounds = _row_bounds(row_starts, n_trees)
        first = bounds[:-1]
        last = bounds[1:] - 1
        if kind is TransitionKind.DIRECTED:
            w = np.zeros((1, 1, 2 * k + 1))
            w[0, 0, k:] = band
            entries = first
        elif kind is TransitionKind.UNDIRECTED:
            w = np.zeros((1, 1, 2 * k + 1))
            w[0, 0, k] = band[0]
            w[0, 0, k + 1 :] += band[1:] / 2
            w[0, 0, :k] += band[1:][::-1] / 2
            entries = np.concatenate([first, last])
        else:
            p_turn = float(motion.p_turn)
            if not 0.0 <= p_turn <= 1.0:
                raise ValueError("p_turn must be in [0, 1]")
            w = np.zeros((2, 2, 2 * k + 1))
            w[0, 0, k:] = (1 - p_turn) * band
            w[1, 1, : k + 1] = (1 - p_turn) * band[::-1]
            w[0, 1, : k + 1] = p_turn * band[::-1]
            w[1, 0, k:] = p_turn * band
            entries = np.concatenate([first, last + n_trees])
        return cls.build(row_starts, n_trees, w, entries)

    def predict(self, alpha: np.ndarray) -> np.ndarray:
        """``A^T alpha`` (S,) -> (S,): the predicted state distribution of the next step."""
        alpha = np.ascontiguousarray(alpha, dtype=np.float64)
        out = _predict.sized(self.n_states)(alpha, self.weights, self.row_bounds, self.n_trees)
        mass = float(np.dot(alpha, self.overhang))
        _spread(out, self.entries, mass / self.entries.size)
        return out

    def predict_sparse(self, alpha: np.ndarray, support: np.ndarray) -> np.ndarray:
        """``A^T alpha`` when ``alpha`` (S,) is zero outside ``support`` (M,) int64.

        O(M (2K+1) + S) (the output is dense); equal to :meth:`predict` for such ``alpha``.
        """
        alpha = np.ascontiguousarray(alpha, dtype=np.float64)
        support = np.ascontiguousarray(support, dtype=np.int64)
        out = _predict_sparse(
            alpha, support, self.weights, self.row_bounds, self.row_of, self.n_trees
        )
        mass = float(np.dot(alpha[support], self.overhang[support]))
        _spread(out, self.entries, mass / self.entries.size)
        return out

    def backward(self, beta: np.ndarray) -> np.ndarray:
        """``A beta`` (S,) -> (S,)."""
        beta = np.ascontiguousarray(beta, dtype=np.float64)
        mean_entry = float(beta[self.entries].sum()) / self.entries.size
        return _backward.sized(self.n_states)(
            beta,
            self.weights,
            self.row_bounds,
            self.n_trees,
            self.overhang,
            mean_entry,
        )


def _row_bounds(row_starts: np.ndarray, n_trees: int) -> np.ndarray:
    starts = np.asarray(row_starts, dtype=np.int64).ravel()
    if n_trees < 1 or starts.size == 0 or starts[0] != 0:
        raise ValueError("need n_trees >= 1 and row_starts starting at 0")
    bounds = np.append(starts, np.int64(n_trees))
    if np.any(np.diff(bounds) <= 0):
        raise ValueError("row_starts must be strictly increasing and below n_trees")
    return bounds


@sized_kernel()
def _overhang(w, bounds, row_of, n):
    nb = w.shape[0]
    kk = (w.shape[2] - 1) // 2
    out = np.zeros(nb * n)
    for s in numba.prange(nb * n):
        b = s // n
        i = s - b * n
        r = row_of[i]
        lo = bounds[r]
        hi = bounds[r + 1]
        acc = 0.0
        for b2 in range(nb):
            for m in range(2 * kk + 1):
                j = i + m - kk
                if j < lo or j >= hi:
                    acc += w[b, b2, m]
        out[s] = acc
    return out


@sized_kernel()
def _predict(alpha, w, bounds, n):
    # out[b, j] = sum_{b1, k} w[b1, b, k] alpha[b1, j - k], j and j - k in the same row;
    # row by row so the innermost loop is a contiguous axpy
    nb = w.shape[0]
    kk = (w.shape[2] - 1) // 2
    out = np.zeros(nb * n)
    for r in numba.prange(bounds.size - 1):
        lo = bounds[r]
        hi = bounds[r + 1]
        for b in range(nb):
            ob = b * n
            for b1 in range(nb):
                for m in range(2 * kk + 1):
                    wt = w[b1, b, m]
                    if wt == 0.0:
                        continue
                    k = m - kk
                    ab = b1 * n - k
                    for j in range(max(lo, lo + k), min(hi, hi + k)):
                        out[ob + j] += wt * alpha[ab + j]
    return out


@numba.njit(cache=True)
def _predict_sparse(alpha, support, w, bounds, row_of, n):
    # scatter form of _predict from the states in `support` only (alpha is 0 elsewhere)
    nb = w.shape[0]
    kk = (w.shape[2] - 1) // 2
    out = np.zeros(nb * n)
    for s in support:
        b = s // n
        i = s - b * n
        r = row_of[i]
        lo = bounds[r]
        hi = bounds[r + 1]
        a = alpha[s]
        for b2 in range(nb):
            base = b2 * n
            for m in range(2 * kk + 1):
                wt = w[b, b2, m]
                if wt == 0.0:
                    continue
                j = i + m - kk
                if j >= lo and j < hi:
                    out[base + j] += wt * a
    return out


@numba.njit(cache=True)
def _spread(out, entries, share):
    for e in entries:
        out[e] += share


@sized_kernel()
def _backward(beta, w, bounds, n, overhang, mean_entry):
    # out[b, i] = o[b, i] mean(beta[E]) + sum_{b2, k} w[b, b2, k] beta[b2, i + k] (same row)
    nb = w.shape[0]
    kk = (w.shape[2] - 1) // 2
    out = overhang * mean_entry
    for r in numba.prange(bounds.size - 1):
        lo = bounds[r]
        hi = bounds[r + 1]
        for b in range(nb):
            ob = b * n
            for b2 in range(nb):
                for m in range(2 * kk + 1):
                    wt = w[b, b2, m]
                    if wt == 0.0:
                        continue
                    k = m - kk
                    bb = b2 * n + k
                    for i in range(max(lo, lo - k), min(hi, hi - k)):
                        out[ob + i] += wt * beta[bb + i]
    return out


@dataclass(frozen=True)
class FilterStep:
    """One step of the scaled forward algorithm (:func:`filter_step`).

    Attributes
    ----------
    alpha : (S,) float64
        Filtered posterior ``p(state_t | o_0..t)``, sums to 1.
    log_scale : float
        ``log c_t``, the log of the normaliser (the step's log-likelihood contribution).
    support : (M,) int64 or None
        States where ``alpha`` may be non-zero when the emission was evaluated on a subset
        (pruning); None when it was evaluated everywhere.
    """

    alpha: np.ndarray
    log_scale: float
    support: np.ndarray | None


#: an emission callback: ``emission(None)`` -> (S,) likelihoods of every state,
#: ``emission(states)`` -> (M,) likelihoods of the states (M,) int64 only
Emission = Callable[[np.ndarray | None], np.ndarray]


def _table_emission(values: np.ndarray) -> Emission:
    """An :data:`Emission` over a precomputed (S,) likelihood vector."""

    def emit(states: np.ndarray | None) -> np.ndarray:
        return values if states is None else values[states]

    return emit


def filter_step(
    prev: FilterStep | None,
    startprob: np.ndarray,
    transition: TransitionOperator,
    emission: Emission,
    allowed: tuple[int, int] | None = None,
    prune_below: float = 0.0,
    t: int = 0,
) -> FilterStep:
    """One step of the scaled forward algorithm (filtering) [Rabiner 1989]: the only one.

    predict (``startprob`` on the first step, else ``A^T alpha``), restrict to the ``allowed``
    state range ``[lo, hi)``, multiply by the emission, normalise.

    Pruning (exact up to a bound): with ``prune_below > 0``, after the first step, the emission
    is evaluated only on states whose predicted probability exceeds ``prune_below`` (unless
    they are more than a quarter of all states). The dropped predicted mass is at most
    ``S * prune_below``.

    Parameters
    ----------
    prev : the previous step, or None for the first one.
    startprob : (S,) float, the prior before the first observation.
    transition : TransitionOperator
    emission : Emission (see :data:`Emission`)
    allowed : (lo, hi), optional; states outside get probability 0 (e.g. a known gear).
    prune_below : float, predicted probability below which a state is not evaluated.
    t : step number, for error messages.
    """
    n_s = transition.n_states
    if prev is None:
        pred = np.array(startprob, dtype=np.float64)
    elif prev.support is not None and hasattr(transition, "predict_sparse"):
        pred = transition.predict_sparse(prev.alpha, prev.support)  # type: ignore[attr-defined]
    else:
        pred = transition.predict(prev.alpha)
    if allowed is not None:
        lo, hi = allowed
        pred[:lo] = 0.0
        pred[hi:] = 0.0
    support = None
    if prune_below > 0 and prev is not None:
        support = np.flatnonzero(pred > prune_below)
        if support.size > n_s // 4:
            support = None
    if support is None:
        alpha = pred * emission(None)
        c = float(alpha.sum())
    else:
        alpha = np.zeros(n_s)
        vals = pred[support] * emission(support)
        alpha[support] = vals
        c = float(vals.sum())
    if not c > 0 or not np.isfinite(c):
        raise FloatingPointError(f"step {t}: every state has zero (or non-finite) probability")
    alpha /= c
    return FilterStep(alpha, float(np.log(c)), support)


def forward(
    startprob: np.ndarray, likelihood: np.ndarray, transition: TransitionOperator
) -> tuple[np.ndarray, np.ndarray]:
    """Scaled forward algorithm (filtering) [Rabiner 1989].

    Parameters
    ----------
    startprob : (S,) float
        Prior over states before the first observation.
    likelihood : (T, S) float
        Emission likelihoods ``p(o_t | state)`` (any positive scale per step).
    transition : TransitionOperator
        A, with rows summing to 1.

    Returns
    -------
    alpha : (T, S) float64
        Filtered posteriors ``p(state_t | o_0..t)`` (each row sums to 1).
    log_scale : (T,) float64
        ``log c_t``; ``log_scale.sum()`` is the log-likelihood of the sequence (plus whatever
        per-step scale the caller removed from ``likelihood``).
    """
    lik = np.asarray(likelihood, dtype=np.float64)
    n_t, n_s = lik.shape
    alpha = np.empty((n_t, n_s))
    log_scale = np.empty(n_t)
    step: FilterStep | None = None
    for t in range(n_t):
        step = filter_step(step, startprob, transition, _table_emission(lik[t]), t=t)
        alpha[t] = step.alpha
        log_scale[t] = step.log_scale
    return alpha, log_scale


def backward(
    likelihood: np.ndarray, transition: TransitionOperator, log_scale: np.ndarray
) -> np.ndarray:
    """Scaled backward pass: (T, S) beta with ``beta[t] = A (lik[t+1] beta[t+1]) / c[t+1]``."""
    lik = np.asarray(likelihood, dtype=np.float64)
    n_t, n_s = lik.shape
    scale = np.exp(np.asarray(log_scale, dtype=np.float64))
    beta = np.empty((n_t, n_s))
    beta[-1] = 1.0
    for t in range(n_t - 2, -1, -1):
        beta[t] = transition.backward(lik[t + 1] * beta[t + 1]) / scale[t + 1]
    return beta


def forward_backward(
    startprob: np.ndarray, likelihood: np.ndarray, transition: TransitionOperator
) -> tuple[np.ndarray, float]:
    """Smoothed posteriors (forward-backward, Rabiner 1989).

    Parameters
    ----------
    startprob : (S,) float
    likelihood : (T, S) float
    transition : TransitionOperator

    Returns
    -------
    posterior : (T, S) float64
        ``p(state_t | o_0..T-1)``, rows sum to 1.
    log_likelihood : float
        ``log p(o_0..T-1)`` (in the units of ``likelihood``).
    """
    alpha, log_scale = forward(startprob, likelihood, transition)
    beta = backward(likelihood, transition, log_scale)
    return alpha * beta, float(log_scale.sum())


def forward_backward_best(
    startprob: np.ndarray,
    emission: Callable[[int], np.ndarray],
    n_steps: int,
    transition: TransitionOperator,
    n_groups: int | None = None,
) -> SmoothedBest:
    """Forward-backward keeping only the most probable state (and group) per step.

    Holds the (T, S) filtered table but no emission table: ``emission(t)`` is called twice per
    step (forward and backward pass), so memory is T*S float64 plus O(S).

    Parameters
    ----------
    startprob : (S,) float
    emission : callable t -> (S,) float
        Emission likelihoods of step t (must be the same on both calls).
    n_steps : int
        T.
    transition : TransitionOperator
    n_groups : int, optional
        G, dividing S: states ``s`` with the same ``s mod G`` form a group (e.g. the two
        directions of a tree); the group posterior is their sum.

    Returns
    -------
    SmoothedBest
    """
    n_s = transition.n_states
    groups = n_groups or n_s
    alpha = np.empty((n_steps, n_s))
    log_scale = np.empty(n_steps)
    step: FilterStep | None = None
    for t in range(n_steps):
        step = filter_step(step, startprob, transition, _table_emission(emission(t)), t=t)
        alpha[t] = step.alpha
        log_scale[t] = step.log_scale
    best_state = np.empty(n_steps, dtype=np.int64)
    best = np.empty(n_steps, dtype=np.int64)
    prob = np.empty(n_steps)
    beta = np.ones(n_s)
    for t in range(n_steps - 1, -1, -1):
        if t < n_steps - 1:
            beta = transition.backward(emission(t + 1) * beta) / np.exp(log_scale[t + 1])
        post = alpha[t] * beta
        best_state[t] = int(np.argmax(post))
        grouped = post.reshape(-1, groups).sum(axis=0) if groups != n_s else post
        best[t] = int(np.argmax(grouped))
        prob[t] = grouped[best[t]]
    return SmoothedBest(best, prob, best_state, float(log_scale.sum()))


@dataclass(frozen=True)
class SmoothedBest:
    """Result of :func:`forward_backward_best`.

    Attributes
    ----------
    best : (T,) int64
        Argmax of the smoothed group posterior (the state itself without groups).
    probability : (T,) float64
        Its smoothed posterior.
    best_state : (T,) int64
        Argmax of the smoothed state posterior.
    log_likelihood : float
    """

    best: np.ndarray
    probability: np.ndarray
    best_state: np.ndarray
    log_likelihood: float
