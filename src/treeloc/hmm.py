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

Row ends within a pass (ours)
-----------------------------
When the caller knows that a step stays in the same row pass (its odometry shows no turn), the
vehicle cannot have left its row: ``clamp_ends`` sends every move past a row end to the row's end
tree (in the move's target block) instead of spreading it over the entries, so ``o = 0``:

    A[(b, i), (b', clip(i + k, lo, hi - 1))] += W[b, b', k]

Jumps (ours)
------------
A step may replace the band by a *jump* (:class:`Jump`): from each source state s a sparse set
of targets with weights ``J[s, .]`` summing to at most 1, the rest of s's mass spread evenly
over the entries::

    A_t[s, s'] = J[s, s'] + (1 - sum_s'' J[s, s'']) [s' in E] / |E|

(:class:`JumpStep`; rows sum to 1 by construction). A jump may instead fix the share ``f`` of
each source spread over the entries (``Jump.entry_share``)::

    A_t[s, s'] = J[s, s'] + f [s' in E] / |E|,      sum_s' J[s, s'] <= 1 - f

so a source whose jump weights sum to less than ``1 - f`` loses the difference: the jump is
then an observation as well as a move (the lost mass is evidence the step's normaliser takes),
not only a control input. A step may instead bring its own band
(:data:`StepJump`: a :class:`BandTransition`, e.g. one weighted by an observed advance, whose
rows sum to at most 1: the lost mass is evidence the step's normaliser takes). The map model
uses a jump where the query goes
from one row pass to the next: the turn's odometry says where the vehicle went (and how well
each source explains it), and a fixed share is a floor on every entry (:mod:`treeloc.localise`).

Sparse filtering and pruning (exact up to a stated bound)
---------------------------------------------------------
:func:`filter_step` is the one forward step. Once a step's posterior is sparse (a ``support``
of M states), the next prediction is scattered from those M states into a sparse accumulator
(:class:`FilterWorkspace`) in O(M (2K+1) B); the even row-end spread (rank one) is carried as
one *pending* scalar over the E entries. Nothing per step is O(S).

Pruning with a bound ``eps`` (``prune_mass``): the predicted states are grouped by the binary
exponent of their mass (O(M)) and their emissions asked for largest first - a first group
holding all but ``1e-3`` of the mass, then as many more as needed - until the unevaluated
remainder ``d`` (states and, unless it is put on the entries, the pending spread) is at most
``eps * c``, c the normaliser of the evaluated states. Emissions are at most 1, so the dropped
states could have added at most ``d`` to the normaliser: the posterior differs from the exact
Bayes update of the same prior by at most ``d / c <= eps`` in total variation
(:attr:`FilterStep.tv_bound`). A well-explained step (c large) drops more, a surprised one
(c small: wrong odometry, a kidnapped start) keeps more. A pending spread too heavy to drop
unseen (a turn's floor) keeps half of the budget: the emissions of its entries are asked for in
one call (``entry_emission``: the map model reads them from a compact copy of the entry trees'
signatures, a few ms at 10^6 trees) and its contributions ``share * emission``, now exact, are
dropped smallest first within the rest of the budget; only the entries that the observation
does not rule out become states, so the next steps stay small. A surprised step (wrong
odometry, a kidnapping) keeps every entry the observation fits. What is left of ``eps`` then
trims the posterior's tail (dropping posterior mass q moves it by q). Errors of successive steps
add up in practice (tests).

Offline smoothing in O(sqrt(T) S) memory
----------------------------------------
:func:`smooth` keeps the forward pass's filtered step every ``k ~ sqrt(T / 2)`` steps and, on
the backward pass, recomputes each segment from its checkpoint with the same
:func:`filter_step`: the posteriors are those of the full (T, S) tables (:func:`forward_backward`)
while holding ``T / k + 2 k`` vectors of S float64.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import StrEnum
from functools import cached_property
from typing import Protocol

import numba
import numpy as np

from treeloc._kernels import sized_kernel

__all__ = [
    "BandTransition",
    "EntryEmission",
    "FilterStep",
    "FilterWorkspace",
    "Jump",
    "StepJump",
    "JumpStep",
    "MotionWeights",
    "SmoothedBest",
    "SparseJump",
    "TransitionKind",
    "TransitionOperator",
    "backward",
    "csr_rows",
    "filter_step",
    "forward",
    "forward_backward",
    "forward_backward_best",
    "smooth",
    "step_operator",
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
        Entry states (indices in [0, B*N)), sorted; overhang mass is spread evenly over them
        (a state listed twice, e.g. the one tree of a one-tree row, gets two shares).
    overhang : (B*N,) float64
        Row-end overhang mass of every state (all zero with ``clamp_ends``).
    clamp_ends : bool
        Moves past a row end stop at the row's end tree (in the target block) instead of being
        spread over the entries: the row-end term of a step known to stay in its row pass
        (module docstring, "Row ends within a pass").
    move_xy : (N, 2) float64, optional
        Tree positions; with ``advance_m`` each move i -> j is weighted by the likelihood of an
        observed advance given the distance ``|xy[j] - xy[i]|`` (:meth:`with_advance`).
    advance_m, advance_sigma_m, advance_floor : float
        The observed advance (NaN: none), its 1-sigma and the likelihood's floor: a move's
        weight is multiplied by ``floor + (1 - floor) exp(-(advance - d)^2 / 2 sigma^2)``; the
        step is then sub-stochastic (the lost mass is evidence the normaliser takes).
    """

    n_trees: int
    row_bounds: np.ndarray
    row_of: np.ndarray
    weights: np.ndarray
    entries: np.ndarray
    overhang: np.ndarray
    clamp_ends: bool = False
    move_xy: np.ndarray | None = None
    advance_m: float = float("nan")
    advance_sigma_m: float = 1.0
    advance_floor: float = 1.0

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
        cls,
        row_starts: np.ndarray,
        n_trees: int,
        weights: np.ndarray,
        entries: np.ndarray,
        clamp_ends: bool = False,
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
        clamp_ends : bool
            Stop moves at row ends instead of spreading them (see the class docstring).
        """
        bounds = _row_bounds(row_starts, n_trees)
        w = np.ascontiguousarray(weights, dtype=np.float64)
        if w.ndim != 3 or w.shape[0] != w.shape[1] or w.shape[2] % 2 != 1:
            raise ValueError("weights must be (B, B, 2K+1)")
        if np.any(w < 0) or not np.allclose(w.sum(axis=(1, 2)), 1.0, atol=1e-12):
            raise ValueError("weights must be >= 0 and sum to 1 per source block")
        ent = np.sort(np.asarray(entries, dtype=np.int64).ravel())
        if ent.size == 0 or ent.min() < 0 or ent.max() >= w.shape[0] * n_trees:
            raise ValueError("entries must be a non-empty set of valid states")
        row_of = np.repeat(np.arange(bounds.size - 1, dtype=np.int32), np.diff(bounds))
        if clamp_ends:
            over = np.zeros(w.shape[0] * n_trees)
        else:
            over = _overhang.sized(w.shape[0] * n_trees)(w, bounds, row_of, n_trees)
        return cls(int(n_trees), bounds, row_of, w, ent, over, bool(clamp_ends))

    def with_clamped_ends(self) -> BandTransition:
        """The same band with ``clamp_ends`` (entries kept: jumps still spread over them)."""
        if self.clamp_ends:
            return self
        return dataclasses.replace(self, overhang=np.zeros(self.n_states), clamp_ends=True)

    def with_advance(
        self, move_xy: np.ndarray, advance_m: float, sigma_m: float, floor: float
    ) -> BandTransition:
        """The clamped band of one step whose advance is observed (class docstring)."""
        xy = np.ascontiguousarray(move_xy, dtype=np.float64)
        if xy.shape != (self.n_trees, 2):
            raise ValueError(f"move_xy must be ({self.n_trees}, 2)")
        if not (sigma_m > 0 and 0 < floor <= 1):
            raise ValueError("advance sigma must be > 0 and its floor in (0, 1]")
        band = self.with_clamped_ends()
        return dataclasses.replace(
            band,
            move_xy=xy,
            advance_m=float(advance_m),
            advance_sigma_m=float(sigma_m),
            advance_floor=float(floor),
        )

    def _advance_args(self) -> tuple[np.ndarray, float, float, float]:
        """(xy, advance, sigma, floor) for the kernels; advance NaN when there is none."""
        if self.move_xy is None:
            return _NO_XY, float("nan"), 1.0, 1.0
        return self.move_xy, self.advance_m, self.advance_sigma_m, self.advance_floor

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

    def predict_parts(self, alpha: np.ndarray) -> tuple[np.ndarray, float]:
        """``A^T alpha`` without the row-end spread, and the mass of that spread (overhang)."""
        alpha = np.ascontiguousarray(alpha, dtype=np.float64)
        out = _predict.sized(self.n_states)(
            alpha,
            self.weights,
            self.row_bounds,
            self.n_trees,
            self.clamp_ends,
            *self._advance_args(),
        )
        if self.clamp_ends:
            return out, 0.0
        return out, float(np.dot(alpha, self.overhang))

    def predict(self, alpha: np.ndarray) -> np.ndarray:
        """``A^T alpha`` (S,) -> (S,): the predicted state distribution of the next step."""
        out, mass = self.predict_parts(alpha)
        _spread(out, self.entries, mass / self.entries.size)
        return out

    def predict_sparse(self, alpha: np.ndarray, support: np.ndarray) -> np.ndarray:
        """``A^T alpha`` when ``alpha`` (S,) is zero outside ``support`` (M,) int64.

        O(M (2K+1) + S) (the output is dense); equal to :meth:`predict` for such ``alpha``.
        """
        alpha = np.ascontiguousarray(alpha, dtype=np.float64)
        support = np.ascontiguousarray(support, dtype=np.int64)
        out = _predict_sparse(
            alpha,
            support,
            self.weights,
            self.row_bounds,
            self.row_of,
            self.n_trees,
            self.clamp_ends,
            *self._advance_args(),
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
            self.clamp_ends,
            *self._advance_args(),
        )


#: the kernels' move_xy when a band has none
_NO_XY = np.zeros((1, 2))


@numba.njit(cache=True, inline="always")
def _fit(xy, i, j, adv, sig, flo):
    """Likelihood (relative, floor..1) of the advance ``adv`` for a move i -> j (1 if none)."""
    if adv != adv:  # NaN: no advance observed
        return 1.0
    d = np.hypot(xy[j, 0] - xy[i, 0], xy[j, 1] - xy[i, 1])
    z = (adv - d) / sig
    return flo + (1.0 - flo) * np.exp(-0.5 * z * z)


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
def _predict(alpha, w, bounds, n, clamp, xy, adv, sig, flo):
    # out[b, j] = sum_{b1, k} w[b1, b, k] alpha[b1, j - k], j and j - k in the same row;
    # row by row so the innermost loop is a contiguous axpy. With clamp, moves past a row end
    # land on the row's end tree. With an advance (adv not NaN) each move is weighted by _fit.
    nb = w.shape[0]
    kk = (w.shape[2] - 1) // 2
    out = np.zeros(nb * n)
    odo = adv == adv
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
                    if odo:
                        for j in range(max(lo, lo + k), min(hi, hi + k)):
                            out[ob + j] += wt * _fit(xy, j - k, j, adv, sig, flo) * alpha[ab + j]
                    else:
                        for j in range(max(lo, lo + k), min(hi, hi + k)):
                            out[ob + j] += wt * alpha[ab + j]
                    if clamp and k > 0:
                        acc = 0.0
                        for i in range(max(lo, hi - k), hi):
                            acc += alpha[b1 * n + i] * _fit(xy, i, hi - 1, adv, sig, flo)
                        out[ob + hi - 1] += wt * acc
                    elif clamp and k < 0:
                        acc = 0.0
                        for i in range(lo, min(hi, lo - k)):
                            acc += alpha[b1 * n + i] * _fit(xy, i, lo, adv, sig, flo)
                        out[ob + lo] += wt * acc
    return out


@numba.njit(cache=True)
def _predict_sparse(alpha, support, w, bounds, row_of, n, clamp, xy, adv, sig, flo):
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
                if j < lo or j >= hi:
                    if not clamp:
                        continue
                    j = lo if j < lo else hi - 1
                out[base + j] += wt * _fit(xy, i, j, adv, sig, flo) * a
    return out


@numba.njit(cache=True)
def _spread(out, entries, share):
    for e in entries:
        out[e] += share


@sized_kernel()
def _backward(beta, w, bounds, n, overhang, mean_entry, clamp, xy, adv, sig, flo):
    # out[b, i] = o[b, i] mean(beta[E]) + sum_{b2, k} w[b, b2, k] beta[b2, i + k] (same row;
    # with clamp, i + k past a row end is the row's end tree)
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
                        out[ob + i] += wt * _fit(xy, i, i + k, adv, sig, flo) * beta[bb + i]
                    if clamp and k > 0:
                        end = beta[b2 * n + hi - 1]
                        for i in range(max(lo, hi - k), hi):
                            out[ob + i] += wt * _fit(xy, i, hi - 1, adv, sig, flo) * end
                    elif clamp and k < 0:
                        end = beta[b2 * n + lo]
                        for i in range(lo, min(hi, lo - k)):
                            out[ob + i] += wt * _fit(xy, i, lo, adv, sig, flo) * end
    return out


class Jump(Protocol):
    """A one-step transition that replaces the band (module docstring, "Jumps").

    ``weights(states)`` gives, for each source state, sparse target states with weights summing
    to at most 1; the rest of the source's mass is spread evenly over the entries, or, when
    ``entry_share`` is a number f, exactly f of it (the weights then sum to at most 1 - f and
    what they leave below it is lost: a sub-stochastic step). A step may also bring its own
    :class:`BandTransition` in place of the run's (:data:`StepJump`, e.g. a band whose advance is
    observed, :meth:`BandTransition.with_advance`).
    """

    #: None: the rest of each source's mass goes to the entries; f in [0, 1]: exactly f does
    entry_share: float | None

    def weights(self, states: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """CSR rows of the sources ``states`` (M,) int64.

        Returns
        -------
        indptr : (M+1,) int64
        targets : (nnz,) int64
            Target states; ``targets[indptr[m]:indptr[m+1]]`` are those of ``states[m]``.
        weights : (nnz,) float64
            >= 0, summing to at most 1 per source.
        """
        ...


@dataclass(frozen=True)
class SparseJump:
    """A :class:`Jump` held as an explicit CSR matrix over all S source states.

    Parameters
    ----------
    indptr : (S+1,) int64
    targets : (nnz,) int64
    weights : (nnz,) float64
        Row s: ``targets[indptr[s]:indptr[s+1]]`` with ``weights[...]``, summing to <= 1
        (to <= 1 - ``entry_share`` when it is given).
    entry_share : float, optional
        See :attr:`Jump.entry_share` (None: the rest of each source's mass).
    """

    indptr: np.ndarray
    targets: np.ndarray
    weights_: np.ndarray
    entry_share: float | None = None

    @classmethod
    def from_dense(cls, j: np.ndarray, entry_share: float | None = None) -> SparseJump:
        """From a dense (S, S) matrix of jump weights (rows summing to <= 1 - entry_share)."""
        j = np.asarray(j, dtype=np.float64)
        if j.ndim != 2 or j.shape[0] != j.shape[1] or np.any(j < 0):
            raise ValueError("a jump matrix must be (S, S) and >= 0")
        if entry_share is not None and not 0.0 <= entry_share <= 1.0:
            raise ValueError("entry_share must be in [0, 1]")
        cap = 1.0 if entry_share is None else 1.0 - float(entry_share)
        if np.any(j.sum(axis=1) > cap + 1e-12):
            raise ValueError("jump weights must sum to at most 1 - entry_share per source state")
        rows, cols = np.nonzero(j)
        indptr = np.zeros(j.shape[0] + 1, dtype=np.int64)
        np.cumsum(np.bincount(rows, minlength=j.shape[0]), out=indptr[1:])
        return cls(indptr, cols.astype(np.int64), j[rows, cols], entry_share)

    def weights(self, states: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """CSR rows of ``states`` (see :meth:`Jump.weights`)."""
        return csr_rows(self.indptr, self.targets, self.weights_, states)


def csr_rows(
    indptr: np.ndarray, targets: np.ndarray, weights: np.ndarray, states: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The rows ``states`` (M,) of a CSR matrix, as a CSR matrix of M rows."""
    states = np.asarray(states, dtype=np.int64)
    a = indptr[states]
    counts = indptr[states + 1] - a
    out_ptr = np.zeros(states.size + 1, dtype=np.int64)
    np.cumsum(counts, out=out_ptr[1:])
    pos = np.repeat(a - out_ptr[:-1], counts) + np.arange(out_ptr[-1])
    return out_ptr, targets[pos], weights[pos]


@dataclass(frozen=True)
class JumpStep:
    """The transition of a step with a jump: ``A[s] = J[s] + (1 - sum J[s]) u_E``, or
    ``J[s] + f u_E`` with the jump's ``entry_share`` f (module docstring).

    Parameters
    ----------
    jump : Jump
    entries : (E,) int64
        Entry states over which the rest of each source's mass is spread evenly.
    n_states : int
        S.
    """

    jump: Jump
    entries: np.ndarray
    n_states: int

    def predict_parts(self, alpha: np.ndarray) -> tuple[np.ndarray, float]:
        """``A^T alpha`` without the even spread over the entries, and the mass of that spread."""
        src = np.flatnonzero(alpha)
        indptr, targets, w = self.jump.weights(src)
        counts = np.diff(indptr)
        a = np.repeat(alpha[src], counts)
        out = np.bincount(targets, weights=w * a, minlength=self.n_states).astype(np.float64)
        kept = np.bincount(np.repeat(np.arange(src.size), counts), weights=w, minlength=src.size)
        pending = float(np.dot(alpha[src], _spread_share(self.jump, kept)))
        return out, pending

    def predict(self, alpha: np.ndarray) -> np.ndarray:
        """``A^T alpha`` (S,) -> (S,)."""
        out, pending = self.predict_parts(np.asarray(alpha, dtype=np.float64))
        _spread(out, self.entries, pending / self.entries.size)
        return out

    def backward(self, beta: np.ndarray) -> np.ndarray:
        """``A beta`` (S,) -> (S,)."""
        beta = np.asarray(beta, dtype=np.float64)
        indptr, targets, w = self.jump.weights(np.arange(self.n_states, dtype=np.int64))
        src = np.repeat(np.arange(self.n_states), np.diff(indptr))
        out = np.bincount(src, weights=w * beta[targets], minlength=self.n_states)
        kept = np.bincount(src, weights=w, minlength=self.n_states)
        mean_entry = float(beta[self.entries].sum()) / self.entries.size
        return out + _spread_share(self.jump, kept) * mean_entry


def _spread_share(jump: Jump, kept: np.ndarray) -> np.ndarray:
    """(M,) share of each source's mass a jump spreads over the entries (``kept``: its weights'
    sums): the rest, or the jump's fixed ``entry_share``."""
    share = getattr(jump, "entry_share", None)
    if share is None:
        return np.clip(1.0 - kept, 0.0, None)
    return np.full(kept.shape, float(share))


#: what may replace the band into one step: a :class:`Jump`, or the step's own band
StepJump = Jump | BandTransition


def step_operator(transition: TransitionOperator, jump: StepJump | None) -> TransitionOperator:
    """The transition into a step: ``transition``, the step's own band, or the
    :class:`JumpStep` of ``jump``."""
    if jump is None:
        return transition
    if isinstance(jump, BandTransition):
        return jump
    entries = getattr(transition, "entries", None)
    if entries is None:
        raise ValueError("a jump needs a transition with entry states (BandTransition)")
    return JumpStep(jump, entries, transition.n_states)


# --- the forward step ---------------------------------------------------------------------------


#: a step whose kept support exceeds this fraction of the states is evaluated densely
DENSE_ABOVE = 0.25


class FilterWorkspace:
    """Scratch arrays of the sparse filter step (one per running filter; not thread-safe).

    A sparse accumulator over the S states: ``acc`` (S,) float64 and ``mark`` (S,) bool are
    all zero between steps; ``touched`` lists the states written in the current step, so a step
    costs O(states touched), never O(S).
    """

    def __init__(self, n_states: int) -> None:
        self.n_states = int(n_states)
        self.acc = np.zeros(self.n_states)
        self.mark = np.zeros(self.n_states, dtype=np.bool_)
        self.touched = np.empty(self.n_states, dtype=np.int64)


@dataclass(frozen=True)
class FilterStep:
    """One step of the scaled forward algorithm (:func:`filter_step`).

    Attributes
    ----------
    values : (M,) or (S,) float64
        The filtered posterior ``p(state_t | o_0..t)`` on ``support`` (sums to 1), or on every
        state when ``support`` is None.
    support : (M,) int64 or None
        States where the posterior may be non-zero (sparse step), None for a dense step.
    log_scale : float
        ``log c_t``, the log of the normaliser (the step's log-likelihood contribution).
    n_states : int
        S.
    dropped : float
        What pruning may have taken from this step's normaliser: the predicted mass of states
        not evaluated (emissions <= 1) plus the exact contributions of evaluated entries of
        the pending spread that were dropped (0 for an exact step).
    tv_bound : float
        ``dropped / c_t``: bound on the total variation between this posterior and the exact
        Bayes update of the same prior (emissions <= 1; module docstring); <= ``prune_mass``.
    """

    values: np.ndarray
    support: np.ndarray | None
    log_scale: float
    n_states: int
    dropped: float = 0.0
    tv_bound: float = 0.0

    @cached_property
    def alpha(self) -> np.ndarray:
        """(S,) float64, the posterior as a dense vector (built on first use for a sparse step)."""
        if self.support is None:
            return self.values
        out = np.zeros(self.n_states)
        out[self.support] = self.values
        return out


#: an emission callback: ``emission(None)`` -> (S,) likelihoods of every state,
#: ``emission(states)`` -> (M,) likelihoods of the states (M,) int64 only
Emission = Callable[[np.ndarray | None], np.ndarray]

#: the emissions of a run of entry states: ``entry_emission(a, b)`` -> (b - a,) likelihoods of
#: ``transition.entries[a:b]`` (what ``emission(entries[a:b])`` gives, from a faster layout)
EntryEmission = Callable[[int, int], np.ndarray]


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
    prune_mass: float = 0.0,
    t: int = 0,
    jump: StepJump | None = None,
    workspace: FilterWorkspace | None = None,
    entry_emission: EntryEmission | None = None,
) -> FilterStep:
    """One step of the scaled forward algorithm (filtering) [Rabiner 1989]: the only one.

    predict (``startprob`` on the first step, else ``A_t^T alpha`` with ``A_t`` the band or the
    step's ``jump``), restrict to the ``allowed`` state range ``[lo, hi)``, multiply by the
    emission, normalise.

    With ``prune_mass = 0`` the step is exact. With ``prune_mass = eps > 0`` the emission is
    asked only for the predicted states that matter, largest predicted mass first, and the
    rest is dropped once it holds at most ``eps`` times the normaliser (module docstring,
    "Sparse filtering"): the posterior is within ``eps`` of the exact update in total variation
    (:attr:`FilterStep.tv_bound`). The even row-end spread is one pending term, put on the
    entries only if it cannot be dropped. A sparse previous step (``prev.support`` not None)
    over a :class:`BandTransition` is predicted in O(support), never O(S).

    Parameters
    ----------
    prev : the previous step, or None for the first one.
    startprob : (S,) float, the prior before the first observation.
    transition : TransitionOperator
    emission : Emission (see :data:`Emission`)
    allowed : (lo, hi), optional; states outside get probability 0 (e.g. a known gear).
    prune_mass : float, bound on the step's total-variation error from pruning (0: exact).
    t : step number, for error messages.
    jump : StepJump, optional; replaces the band for this step (ignored on the first step).
    workspace : FilterWorkspace, optional; scratch for sparse steps (made if needed).
    entry_emission : EntryEmission, optional; the emissions of ``transition.entries[a:b]``
        (a fast path for a pending spread that cannot be dropped; default ``emission``).
    """
    n_s = transition.n_states
    lo, hi = allowed if allowed is not None else (0, n_s)
    entries = getattr(transition, "entries", None)
    # sparse: predicted into the workspace's accumulator in O(support); dense: an (S,) vector
    sparse = (
        prev is not None and prev.support is not None and isinstance(transition, BandTransition)
    )
    ws = workspace if workspace is not None or not sparse else FilterWorkspace(n_s)
    n_t = 0
    pred = np.empty(0)
    if prev is None:
        pred = np.array(startprob, dtype=np.float64)
        pending = 0.0
    elif sparse:
        assert ws is not None and isinstance(transition, BandTransition)
        n_t, pending = _scatter_predict(prev, transition, jump, ws)
    else:
        op = step_operator(transition, jump)
        if hasattr(op, "predict_parts"):
            pred, pending = op.predict_parts(prev.alpha)
        else:
            pred, pending = np.array(op.predict(prev.alpha), dtype=np.float64), 0.0
    # the even row-end spread is one pending term, on the allowed entries
    share = 0.0
    ent = np.empty(0, dtype=np.int64)
    ent_a = ent_b = 0
    if pending > 0 and entries is not None:
        share = pending / entries.size
        ent_a, ent_b = (int(x) for x in np.searchsorted(entries, [lo, hi]))
        ent = entries[ent_a:ent_b]
    eps = float(prune_mass)
    if sparse:
        assert ws is not None
        if eps == 0 and ent.size:
            n_t = _scatter_const(ent, share, ws.acc, ws.mark, ws.touched, n_t)
            ent = ent[:0]
        idx, vals = _gather_reset(ws.acc, ws.mark, ws.touched, n_t, lo, hi)
    else:
        if ent.size:
            _spread(pred, ent, share)
            ent = ent[:0]
        pred[:lo] = 0.0
        pred[hi:] = 0.0
        idx = np.flatnonzero(pred) if eps > 0 else None
        vals = pred[idx] if idx is not None else pred
    if idx is None:
        values = pred * emission(None)
        c, dropped = float(values.sum()), 0.0
    else:
        if entry_emission is None:
            ent_lik: Callable[[], np.ndarray] = lambda: emission(ent)  # noqa: E731
        else:
            ent_lik = lambda: entry_emission(ent_a, ent_b)  # noqa: E731
        idx, values, c, dropped = _evaluate(idx, vals, ent, share, emission, eps, n_s, ent_lik)
    if not c > 0 or not np.isfinite(c):
        raise FloatingPointError(f"step {t}: every state has zero (or non-finite) probability")
    values /= c
    tv = dropped / c
    if eps > 0 and eps - tv > 0:
        # trim the posterior's tail: dropping posterior mass q moves it by q in total variation
        idx, values, q = _trim(idx, values, eps - tv)
        tv += q
    return FilterStep(values, idx, float(np.log(c)), n_s, dropped, tv)


def _trim(
    idx: np.ndarray | None, values: np.ndarray, budget: float
) -> tuple[np.ndarray | None, np.ndarray, float]:
    """Drop the smallest posterior values (whole binary-exponent groups) totalling <= budget."""
    pos = np.flatnonzero(values) if idx is None else np.arange(values.size)
    order, starts, bsum = _bucket_order(values[pos])
    tail = np.cumsum(bsum[::-1])
    n_drop = int(np.searchsorted(tail, budget, side="right"))  # groups dropped, smallest first
    if n_drop == 0 and idx is not None:
        return idx, values, 0.0
    q = float(tail[n_drop - 1]) if n_drop else 0.0
    keep = pos[order[: starts[bsum.size - n_drop]]]
    if idx is None and keep.size > DENSE_ABOVE * values.size:  # stays a dense step
        out = np.zeros_like(values)
        out[keep] = values[keep] / (1.0 - q)
        return None, out, q
    keep.sort()
    kept_idx = keep if idx is None else idx[keep]
    return kept_idx, values[keep] / (1.0 - q), q


#: the first emission call of a pruned step covers the states holding all but this share of the
#: predicted mass (the rest is decided once their normaliser is known)
FIRST_CALL_TAIL = 1e-3


def _evaluate(
    idx: np.ndarray,
    vals: np.ndarray,
    ent: np.ndarray,
    share: float,
    emission: Emission,
    eps: float,
    n_s: int,
    ent_lik: Callable[[], np.ndarray] | None = None,
) -> tuple[np.ndarray | None, np.ndarray, float, float]:
    """Emissions of the predicted states that matter, largest predicted mass first.

    ``idx, vals`` (M,): predicted states and masses; ``ent`` (E',) the allowed entries holding
    ``share`` each of the pending spread (not in ``vals``); ``ent_lik()`` their emissions
    (default ``emission(ent)``). With ``eps > 0`` states are evaluated in binary-exponent
    groups of predicted mass, largest first, until what is left (unevaluated states and the
    pending spread) is at most ``eps * c``, c the normaliser of the evaluated states (it only
    grows as more are evaluated): the dropped mass ``d`` then gives ``tv_bound = d / c <= eps``.
    A pending spread too heavy to drop unseen keeps half of the budget: its entries' emissions
    are asked for (one call) and the smallest contributions ``share * emission`` (exact, not
    bounded) are dropped within what the budget leaves; only the rest become states. Returns
    (states or None for dense, unnormalised posterior values, c, d).
    """
    if eps == 0:
        if idx.size <= DENSE_ABOVE * n_s and not ent.size:
            values = vals * emission(idx)
            return idx, values, float(values.sum()), 0.0
        return _dense(idx, vals, ent, share, emission, n_s)
    p_pend = share * ent.size
    order, starts, bsum = _bucket_order(vals)
    rem = np.concatenate([np.cumsum(bsum[::-1])[::-1][1:], [0.0]])  # mass after each group
    total = float(bsum.sum())
    c = 0.0
    k1 = -1
    liks: list[np.ndarray] = []
    if total > 0:
        k1 = int(np.argmax(rem <= FIRST_CALL_TAIL * total))
        first = order[: starts[k1 + 1]]
        if first.size > DENSE_ABOVE * n_s:
            return _dense(idx, vals, ent, share, emission, n_s)
        liks.append(np.asarray(emission(idx[first]), dtype=np.float64))
        c = float(np.dot(vals[first], liks[0]))
    drop_pending = p_pend <= 0.5 * eps * c
    allow = eps * c - p_pend if drop_pending else 0.5 * eps * c
    k2 = k1
    if bsum.size and (k1 < 0 or rem[k1] > allow):
        k2 = k1 + 1 + int(np.argmax(rem[k1 + 1 :] <= allow))
        extra = order[starts[k1 + 1] : starts[k2 + 1]]
        if starts[k2 + 1] > DENSE_ABOVE * n_s:
            return _dense(idx, vals, ent, share, emission, n_s)
        liks.append(np.asarray(emission(idx[extra]), dtype=np.float64))
        c += float(np.dot(vals[extra], liks[-1]))
    kept = order[: starts[k2 + 1]] if bsum.size else order[:0]
    kept_idx = idx[kept]
    kept_lik = np.concatenate(liks) if liks else np.zeros(0)
    values = vals[kept] * kept_lik
    dropped = float(rem[k2]) if bsum.size and k2 >= 0 else 0.0
    if drop_pending:
        return kept_idx, values, c, dropped + p_pend
    # the pending spread holds too much to drop unseen: its entries' emissions, then the
    # smallest contributions (exact) are dropped within the rest of the budget
    lik_e = np.asarray(emission(ent) if ent_lik is None else ent_lik(), dtype=np.float64)
    contrib = share * lik_e
    e_order, e_starts, e_sum = _bucket_order(contrib)
    tail = np.cumsum(e_sum[::-1])  # smallest groups first
    n_drop = int(np.searchsorted(tail, eps * c - dropped, side="right"))
    if n_drop:
        dropped += float(tail[n_drop - 1])
    keep_e = e_order[: e_starts[e_sum.size - n_drop]]
    # an entry may be listed twice or be a kept state already: one value per state
    states, inv = np.unique(np.concatenate([kept_idx, ent[keep_e]]), return_inverse=True)
    merged = np.bincount(inv, weights=np.concatenate([values, contrib[keep_e]]))
    return states, merged, float(merged.sum()), dropped


def _dense(
    idx: np.ndarray, vals: np.ndarray, ent: np.ndarray, share: float, emission: Emission, n_s: int
) -> tuple[None, np.ndarray, float, float]:
    """Every state evaluated at once (a step whose states that matter are many)."""
    pred = np.zeros(n_s)
    pred[idx] = vals
    if ent.size:
        _spread(pred, ent, share)
    values = pred * emission(None)
    return None, values, float(values.sum()), 0.0


def _scatter_predict(
    prev: FilterStep, band: BandTransition, jump: StepJump | None, ws: FilterWorkspace
) -> tuple[int, float]:
    """Scatter ``A^T alpha`` of a sparse step into the workspace: (states touched, pending)."""
    support = prev.support
    assert support is not None
    if isinstance(jump, BandTransition):
        band, jump = jump, None
    if jump is None:
        return _band_scatter(
            support,
            prev.values,
            band.weights,
            band.row_bounds,
            band.row_of,
            band.n_trees,
            band.overhang,
            band.clamp_ends,
            *band._advance_args(),
            ws.acc,
            ws.mark,
            ws.touched,
        )
    indptr, targets, w = jump.weights(support)
    share = getattr(jump, "entry_share", None)
    fixed = -1.0 if share is None else float(share)
    return _jump_scatter(prev.values, indptr, targets, w, fixed, ws.acc, ws.mark, ws.touched)


@numba.njit(cache=True)
def _band_scatter(
    support, values, w, bounds, row_of, n, overhang, clamp, xy, adv, sig, flo, acc, mark, touched
):
    # scatter form of _predict from the states in `support`; the overhang is returned as one sum
    nb = w.shape[0]
    kk = (w.shape[2] - 1) // 2
    n_t = 0
    pending = 0.0
    for q in range(support.size):
        s = support[q]
        a = values[q]
        if a == 0.0:
            continue
        b = s // n
        i = s - b * n
        r = row_of[i]
        lo = bounds[r]
        hi = bounds[r + 1]
        pending += a * overhang[s]
        for b2 in range(nb):
            base = b2 * n
            for m in range(2 * kk + 1):
                wt = w[b, b2, m]
                if wt == 0.0:
                    continue
                j = i + m - kk
                if j < lo or j >= hi:
                    if not clamp:
                        continue
                    j = lo if j < lo else hi - 1
                x = base + j
                if not mark[x]:
                    mark[x] = True
                    touched[n_t] = x
                    n_t += 1
                acc[x] += wt * _fit(xy, i, j, adv, sig, flo) * a
    return n_t, pending


@numba.njit(cache=True)
def _jump_scatter(values, indptr, targets, w, fixed, acc, mark, touched):
    # fixed < 0: the rest of each source's mass is pending; else exactly `fixed` of it
    n_t = 0
    pending = 0.0
    for q in range(values.size):
        a = values[q]
        kept = 0.0
        for k in range(indptr[q], indptr[q + 1]):
            x = targets[k]
            if not mark[x]:
                mark[x] = True
                touched[n_t] = x
                n_t += 1
            acc[x] += w[k] * a
            kept += w[k]
        if fixed >= 0.0:
            pending += a * fixed
        elif kept < 1.0:
            pending += a * (1.0 - kept)
    return n_t, pending


@numba.njit(cache=True)
def _scatter_const(states, share, acc, mark, touched, n_t):
    for x in states:
        if not mark[x]:
            mark[x] = True
            touched[n_t] = x
            n_t += 1
        acc[x] += share
    return n_t


@numba.njit(cache=True)
def _gather_reset(acc, mark, touched, n_t, lo, hi):
    # the touched states in [lo, hi) with positive mass; every touched entry is reset to zero
    idx = np.empty(n_t, dtype=np.int64)
    vals = np.empty(n_t)
    k = 0
    for q in range(n_t):
        x = touched[q]
        v = acc[x]
        acc[x] = 0.0
        mark[x] = False
        if x >= lo and x < hi and v > 0.0:
            idx[k] = x
            vals[k] = v
            k += 1
    return idx[:k], vals[:k]


#: binary-exponent groups of predicted mass (doubles: exponents -1073 .. 1024)
_N_BUCKETS = 2100
_BUCKET0 = 1075


@numba.njit(cache=True)
def _bucket_order(vals):
    """States grouped by binary exponent of their value, largest group first: O(M).

    Returns ``order`` (M,) (positions into ``vals``, group by group), ``starts`` (G+1,) (group g
    is ``order[starts[g]:starts[g+1]]``) and ``sums`` (G,) of the G non-empty groups.
    """
    m = vals.size
    bucket = np.empty(m, dtype=np.int64)
    counts = np.zeros(_N_BUCKETS, dtype=np.int64)
    sums = np.zeros(_N_BUCKETS)
    for q in range(m):
        v = vals[q]
        b = math.frexp(v)[1] + _BUCKET0 if v > 0.0 else 0
        b = _N_BUCKETS - 1 - min(max(b, 0), _N_BUCKETS - 1)  # 0: the largest values
        bucket[q] = b
        counts[b] += 1
        sums[b] += v
    rank = np.full(_N_BUCKETS, -1, dtype=np.int64)
    n_groups = 0
    for b in range(_N_BUCKETS):
        if counts[b] > 0:
            rank[b] = n_groups
            n_groups += 1
    starts = np.zeros(n_groups + 1, dtype=np.int64)
    gsum = np.zeros(n_groups)
    for b in range(_N_BUCKETS):
        if counts[b] > 0:
            starts[rank[b] + 1] = counts[b]
            gsum[rank[b]] = sums[b]
    for g in range(n_groups):
        starts[g + 1] += starts[g]
    fill = starts[:-1].copy()
    order = np.empty(m, dtype=np.int64)
    for q in range(m):
        g = rank[bucket[q]]
        order[fill[g]] = q
        fill[g] += 1
    return order, starts, gsum


# --- forward, backward, smoothing -----------------------------------------------------------


def _jump_at(jumps: Sequence[StepJump | None] | None, t: int) -> StepJump | None:
    return None if jumps is None or t == 0 else jumps[t]


def forward(
    startprob: np.ndarray,
    likelihood: np.ndarray,
    transition: TransitionOperator,
    jumps: Sequence[StepJump | None] | None = None,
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
    jumps : sequence of T StepJump or None, optional
        ``jumps[t]`` replaces the band into step t (see :class:`Jump`).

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
        step = filter_step(
            step, startprob, transition, _table_emission(lik[t]), t=t, jump=_jump_at(jumps, t)
        )
        alpha[t] = step.alpha
        log_scale[t] = step.log_scale
    return alpha, log_scale


def backward(
    likelihood: np.ndarray,
    transition: TransitionOperator,
    log_scale: np.ndarray,
    jumps: Sequence[StepJump | None] | None = None,
) -> np.ndarray:
    """Scaled backward pass: (T, S) beta with
    ``beta[t] = A_{t+1} (lik[t+1] beta[t+1]) / c[t+1]``."""
    lik = np.asarray(likelihood, dtype=np.float64)
    n_t, n_s = lik.shape
    scale = np.exp(np.asarray(log_scale, dtype=np.float64))
    beta = np.empty((n_t, n_s))
    beta[-1] = 1.0
    for t in range(n_t - 2, -1, -1):
        op = step_operator(transition, _jump_at(jumps, t + 1))
        beta[t] = op.backward(lik[t + 1] * beta[t + 1]) / scale[t + 1]
    return beta


def forward_backward(
    startprob: np.ndarray,
    likelihood: np.ndarray,
    transition: TransitionOperator,
    jumps: Sequence[StepJump | None] | None = None,
) -> tuple[np.ndarray, float]:
    """Smoothed posteriors (forward-backward, Rabiner 1989), holding the (T, S) tables.

    Parameters
    ----------
    startprob : (S,) float
    likelihood : (T, S) float
    transition : TransitionOperator
    jumps : sequence of T StepJump or None, optional

    Returns
    -------
    posterior : (T, S) float64
        ``p(state_t | o_0..T-1)``, rows sum to 1.
    log_likelihood : float
        ``log p(o_0..T-1)`` (in the units of ``likelihood``).
    """
    alpha, log_scale = forward(startprob, likelihood, transition, jumps)
    beta = backward(likelihood, transition, log_scale, jumps)
    return alpha * beta, float(log_scale.sum())


def smooth(
    startprob: np.ndarray,
    emission: Callable[[int], np.ndarray],
    n_steps: int,
    transition: TransitionOperator,
    visit: Callable[[int, np.ndarray], None],
    jumps: Sequence[StepJump | None] | None = None,
    checkpoint_every: int | None = None,
) -> float:
    """Forward-backward in O(sqrt(T) S) memory: a checkpointed forward pass.

    The forward pass keeps the filtered step every ``checkpoint_every`` steps (default
    ``ceil(sqrt(T / 2))``); the backward pass, segment by segment from the end, recomputes a
    segment's filtered steps from its checkpoint with the same :func:`filter_step` (so they are
    bit for bit those of the forward pass) and runs the backward recursion through it. Memory:
    ``T / k`` checkpoints plus ``2 k`` vectors of a segment (filtered and emission), S float64
    each; ``emission(t)`` is called twice per step (as the full-table form needs).

    Parameters
    ----------
    startprob : (S,) float
    emission : callable t -> (S,) float
        Emission likelihoods of step t (must be the same on every call).
    n_steps : int
        T >= 1.
    transition : TransitionOperator
    visit : callable (t, posterior (S,)) -> None
        Called with each smoothed posterior, t = T-1 down to 0 (the array is reused after the
        call returns).
    jumps : sequence of T StepJump or None, optional
    checkpoint_every : int, optional

    Returns
    -------
    float
        The log-likelihood ``sum_t log c_t``.
    """
    if n_steps < 1:
        raise ValueError("need at least one step")
    k = int(checkpoint_every or max(1, int(np.ceil(np.sqrt(n_steps / 2)))))
    checkpoints: dict[int, FilterStep] = {}
    log_scale = np.empty(n_steps)
    step: FilterStep | None = None
    for t in range(n_steps):
        step = filter_step(
            step,
            startprob,
            transition,
            _table_emission(emission(t)),
            t=t,
            jump=_jump_at(jumps, t),
        )
        log_scale[t] = step.log_scale
        if t % k == 0:
            checkpoints[t] = step
    y_next: np.ndarray | None = None  # lik[t+1] * beta[t+1] of the step after the segment
    for a in range(((n_steps - 1) // k) * k, -1, -k):
        b = min(a + k, n_steps)
        alphas: list[np.ndarray] = []
        liks: list[np.ndarray] = []
        seg: FilterStep = checkpoints.pop(a)
        for t in range(a, b):
            lik_t = np.asarray(emission(t), dtype=np.float64)
            if t > a:
                seg = filter_step(
                    seg, startprob, transition, _table_emission(lik_t), t=t, jump=_jump_at(jumps, t)
                )
            alphas.append(seg.alpha)
            liks.append(lik_t)
        for t in range(b - 1, a - 1, -1):
            if y_next is None:
                beta = np.ones(transition.n_states)
            else:
                op = step_operator(transition, _jump_at(jumps, t + 1))
                beta = op.backward(y_next) / np.exp(log_scale[t + 1])
            visit(t, alphas[t - a] * beta)
            y_next = liks[t - a] * beta
    return float(log_scale.sum())


def forward_backward_best(
    startprob: np.ndarray,
    emission: Callable[[int], np.ndarray],
    n_steps: int,
    transition: TransitionOperator,
    n_groups: int | None = None,
    jumps: Sequence[StepJump | None] | None = None,
    checkpoint_every: int | None = None,
) -> SmoothedBest:
    """Forward-backward keeping only the most probable state (and group) per step.

    Runs :func:`smooth` (O(sqrt(T) S) memory, no (T, S) table).

    Parameters
    ----------
    startprob : (S,) float
    emission : callable t -> (S,) float
        Emission likelihoods of step t (must be the same on every call).
    n_steps : int
        T.
    transition : TransitionOperator
    n_groups : int, optional
        G, dividing S: states ``s`` with the same ``s mod G`` form a group (e.g. the two
        directions of a tree); the group posterior is their sum.
    jumps : sequence of T StepJump or None, optional
    checkpoint_every : int, optional
        Checkpoint spacing of :func:`smooth`.

    Returns
    -------
    SmoothedBest
    """
    n_s = transition.n_states
    groups = n_groups or n_s
    best_state = np.empty(n_steps, dtype=np.int64)
    best = np.empty(n_steps, dtype=np.int64)
    prob = np.empty(n_steps)

    def visit(t: int, post: np.ndarray) -> None:
        best_state[t] = int(np.argmax(post))
        grouped = post.reshape(-1, groups).sum(axis=0) if groups != n_s else post
        best[t] = int(np.argmax(grouped))
        prob[t] = grouped[best[t]]

    ll = smooth(startprob, emission, n_steps, transition, visit, jumps, checkpoint_every)
    return SmoothedBest(best, prob, best_state, ll)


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
