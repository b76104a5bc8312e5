"""Localisation: the map HMM over trees, online (filtering) and offline (smoothing) (paper 3.3).

One state per map tree seen from its row side (rows contiguous, trees in scanning order). The
transition operator is :class:`treeloc.hmm.BandTransition` (its docstring gives the formula
used for the lost Eq. 3-4); the emission of a state is the match likelihood
(:mod:`treeloc.likelihood`) of the Eq. 2 difference between the observed signature and the
state's signature: one call of the one-vs-many kernel then a table lookup, O(N) per step.

Direction models (:class:`DirectionModel`):

* DIRECTED (paper): the vehicle drives the rows in scanning order (+1 tree per step).
* UNDIRECTED (paper): it may move either way; the map signature is used as is.
* MIRRORED (ours): the direction is part of the state (2N states). Forward states use the map
  signature and move +1; reverse states use the mirrored signature (the row seen while
  reversing) and move -1; with probability ``p_turn`` it turns round. With a known gear per
  observation (+1 forward, -1 reverse) only that half of the states is allowed.

Online pruning (ours, exact up to a bound): once the belief is concentrated, the emission is
evaluated only on states whose predicted probability exceeds ``prune_mass / S``. The dropped
predicted mass is at most ``prune_mass``, so the filtered posterior differs from the exact one
by at most ``prune_mass / floor`` in total variation per step (floor = likelihood floor),
and errors add up at most linearly over steps. ``prune_mass = 0`` gives the exact filter.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

import numba
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from treeloc.hmm import BandTransition, MotionWeights, TransitionKind, forward_backward_best
from treeloc.likelihood import DifferenceScale, MatchLikelihood, _lookup_one
from treeloc.signatures import (
    FASTMATH,
    Signatures,
    _aligned_l1,
    _segment_reduce,
    serial_below,
)

__all__ = [
    "DirectionModel",
    "LocaliserConfig",
    "MapModel",
    "OnlineLocaliser",
    "StepResult",
    "localise_offline",
    "localise_online_batch",
]


class DirectionModel(StrEnum):
    """How the direction of travel enters the model (module docstring)."""

    DIRECTED = "directed"
    UNDIRECTED = "undirected"
    MIRRORED = "mirrored"


class LocaliserConfig(BaseModel):
    """Map HMM parameters (paper 3.3).

    Parameters
    ----------
    p_self, p_next, p_skip : float
        Probabilities of staying on a tree (split), moving to the next one, skipping 2..K
        ahead (missed / merged trees); normalised to sum to 1.
    skip_decay : float
        Geometric ratio between successive skip lengths.
    max_skip : int
        K, the longest move in trees.
    p_turn : float
        MIRRORED only: probability of reversing direction at a step.
    likelihood_floor : float
        Emission floor (on top of the match likelihood's own floor).
    direction : DirectionModel
    prune_mass : float
        Online only: predicted mass that may be dropped per step (0 = exact filter).
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    p_self: float = Field(0.05, ge=0.0, le=1.0)
    p_next: float = Field(0.85, ge=0.0, le=1.0)
    p_skip: float = Field(0.10, ge=0.0, le=1.0)
    skip_decay: float = Field(0.3, ge=0.0)
    max_skip: int = Field(4, ge=1, le=64)
    p_turn: float = Field(0.01, ge=0.0, le=1.0)
    likelihood_floor: float = Field(1e-3, gt=0.0, le=1.0)
    direction: DirectionModel = DirectionModel.DIRECTED
    prune_mass: float = Field(1e-10, ge=0.0, lt=1.0)

    def motion(self) -> MotionWeights:
        """The hmm-level motion weights."""
        return MotionWeights(
            p_self=self.p_self,
            p_next=self.p_next,
            p_skip=self.p_skip,
            skip_decay=self.skip_decay,
            max_skip=self.max_skip,
            p_turn=self.p_turn,
        )


@dataclass(frozen=True)
class StepResult:
    """One online step.

    Parameters
    ----------
    best_tree : int
        Most probable map tree (summed over directions for MIRRORED).
    probability : float
        Its filtered probability.
    best_state : int
        Most probable state (``tree`` or ``N + tree`` for a reverse state).
    reversed : bool
        The best state is a reverse (mirrored) state.
    posterior : (S,) float64
        Read-only view of the filtered distribution (valid until the next step).
    """

    best_tree: int
    probability: float
    best_state: int
    reversed: bool
    posterior: np.ndarray


class MapModel:
    """The map HMM: transition operator, start prior and emission (paper 3.3).

    Parameters
    ----------
    map_sigs : Signatures
        N map signatures, rows contiguous, in scanning order.
    row_starts : (R,) int
        Index of the first tree of each row (0 first, strictly increasing).
    likelihood : MatchLikelihood
    cfg : LocaliserConfig
    start_row_prior : (R,) float, optional
        Prior over rows for the first observation (spread uniformly over each row's trees);
        default uniform over all trees (kidnapped robot).
    """

    def __init__(
        self,
        map_sigs: Signatures,
        row_starts: np.ndarray,
        likelihood: MatchLikelihood,
        cfg: LocaliserConfig | None = None,
        start_row_prior: np.ndarray | None = None,
    ) -> None:
        self.cfg = cfg or LocaliserConfig()
        self.map_sigs = map_sigs
        self.likelihood = likelihood
        self.n_trees = len(map_sigs)
        kind = TransitionKind(self.cfg.direction.value)
        self.transition = BandTransition.from_motion(
            kind, np.asarray(row_starts), self.n_trees, self.cfg.motion()
        )
        self.n_blocks = self.transition.n_blocks
        self.n_states = self.transition.n_states
        self.floor = max(float(likelihood.floor), float(self.cfg.likelihood_floor))
        # per-tree signature sums: a lower bound of Eq. 2 that skips hopeless trees exactly
        self.map_sums = _segment_reduce(map_sigs.values, map_sigs.offsets, False)
        self.start = self._start(start_row_prior)

    def _start(self, row_prior: np.ndarray | None) -> np.ndarray:
        bounds = self.transition.row_bounds
        n_rows = bounds.size - 1
        if row_prior is None:
            p = np.full(self.n_trees, 1.0 / self.n_trees)
        else:
            rp = np.asarray(row_prior, dtype=np.float64).ravel()
            if rp.shape != (n_rows,) or np.any(rp < 0) or rp.sum() <= 0:
                raise ValueError(f"start_row_prior must be ({n_rows},), >= 0, not all 0")
            rp = rp / rp.sum()
            p = np.repeat(rp / np.diff(bounds), np.diff(bounds))
        return np.tile(p / self.n_blocks, self.n_blocks)

    def _emit(self, obs: np.ndarray, trees: np.ndarray | None, out: np.ndarray) -> None:
        lik = self.likelihood
        per_slice = lik.scale is DifferenceScale.PER_SLICE
        args = (lik.d, lik.value, self.floor, *lik.index)
        v, o = self.map_sigs.values, self.map_sigs.offsets
        sums = self.map_sums
        with serial_below(out.size):
            if trees is None:
                _emission_all(obs, v, o, sums, per_slice, *args, out)
            else:
                _emission_subset(obs, v, o, sums, trees, per_slice, *args, out)

    def _allowed_blocks(self, gear: int | None) -> tuple[bool, bool]:
        if self.n_blocks == 1 or gear is None:
            return True, True
        if gear not in (1, -1):
            raise ValueError(f"gear must be +1, -1 or None, got {gear}")
        return gear == 1, gear == -1

    def emission(self, obs: np.ndarray, gear: int | None = None) -> np.ndarray:
        """(S,) emission likelihoods of one observed signature (L,) for every state."""
        obs = np.ascontiguousarray(obs, dtype=np.float64)
        fwd, rev = self._allowed_blocks(gear)
        n = self.n_trees
        out = np.zeros(self.n_states)
        if fwd:
            self._emit(obs, None, out[:n])
        if self.n_blocks == 2 and rev:
            # d(obs, mirror(sig)) == d(mirror(obs), sig): no mirrored copy of the map is held
            self._emit(obs[::-1].copy(), None, out[n:])
        return out

    def emission_subset(
        self, obs: np.ndarray, states: np.ndarray, gear: int | None = None
    ) -> np.ndarray:
        """(M,) emission likelihoods of the states ``states`` (M,) only."""
        obs = np.ascontiguousarray(obs, dtype=np.float64)
        states = np.asarray(states, dtype=np.int64)
        n = self.n_trees
        out = np.zeros(states.size)
        fwd, rev = self._allowed_blocks(gear)
        is_rev = states >= n
        for allowed, mask, o in ((fwd, ~is_rev, obs), (rev, is_rev, obs[::-1].copy())):
            if not allowed or not mask.any():
                continue
            part = np.empty(int(mask.sum()))
            self._emit(o, np.ascontiguousarray(states[mask] % n), part)
            out[mask] = part
        return out

    def tree_posterior(self, posterior: np.ndarray) -> np.ndarray:
        """(N,) posterior per tree (summed over directions)."""
        return posterior.reshape(self.n_blocks, self.n_trees).sum(axis=0)


class OnlineLocaliser:
    """Online localisation by the forward algorithm (filtering), one observation at a time.

    Parameters are those of :class:`MapModel`. Call :meth:`step` with each observed signature
    in observation order.
    """

    def __init__(
        self,
        map_sigs: Signatures,
        row_starts: np.ndarray,
        likelihood: MatchLikelihood,
        cfg: LocaliserConfig | None = None,
        start_row_prior: np.ndarray | None = None,
    ) -> None:
        self.model = MapModel(map_sigs, row_starts, likelihood, cfg, start_row_prior)
        self.alpha: np.ndarray | None = None
        self.log_likelihood = 0.0
        self.n_steps = 0
        self.support: np.ndarray | None = None
        self.last_support = self.model.n_states

    def reset(self) -> None:
        """Forget the belief (back to the start prior)."""
        self.alpha = None
        self.support = None
        self.log_likelihood = 0.0
        self.n_steps = 0

    def step(self, obs_signature: np.ndarray, gear: int | None = None) -> StepResult:
        """Assimilate one observed signature (L,); gear +1 / -1 / None (unknown)."""
        m = self.model
        n_s = m.n_states
        if self.alpha is None:
            pred = m.start.copy()
        elif self.support is not None:
            pred = m.transition.predict_sparse(self.alpha, self.support)
        else:
            pred = m.transition.predict(self.alpha)
        fwd, rev = m._allowed_blocks(gear)
        if not fwd:
            pred[: m.n_trees] = 0.0
        if not rev:
            pred[m.n_trees :] = 0.0
        support = None
        if m.cfg.prune_mass > 0 and self.alpha is not None:
            # dropped predicted mass <= prune_mass (module docstring)
            support = np.flatnonzero(pred > m.cfg.prune_mass / n_s)
            if support.size > n_s // 4:
                support = None
        if support is None:
            alpha = pred * m.emission(obs_signature, gear)
            self.last_support = n_s
            c = float(alpha.sum())
        else:
            alpha = np.zeros(n_s)
            vals = pred[support] * m.emission_subset(obs_signature, support, gear)
            alpha[support] = vals
            self.last_support = int(support.size)
            c = float(vals.sum())
        if not c > 0:
            raise FloatingPointError("every state has zero probability (check gear / prior)")
        alpha /= c
        self.log_likelihood += float(np.log(c))
        self.alpha = alpha
        self.support = support
        self.n_steps += 1
        best_tree, p_tree, best_state = self._best(alpha, support)
        view = alpha.view()
        view.flags.writeable = False
        return StepResult(best_tree, p_tree, best_state, best_state >= m.n_trees, view)

    def _best(self, alpha: np.ndarray, support: np.ndarray | None) -> tuple[int, float, int]:
        m = self.model
        n = m.n_trees
        if support is None:
            trees = m.tree_posterior(alpha)
            best_tree = int(np.argmax(trees))
            return best_tree, float(trees[best_tree]), int(np.argmax(alpha))
        a = alpha[support]
        best_state = int(support[np.argmax(a)])
        if m.n_blocks == 1:
            return best_state, float(alpha[best_state]), best_state
        partner = np.where(support < n, support + n, support - n)
        tree_p = a + alpha[partner]
        k = int(np.argmax(tree_p))
        return int(support[k] % n), float(tree_p[k]), best_state


@numba.njit(cache=True, inline="always", fastmath=FASTMATH)
def _emit_one(obs, obs_sum, sig, sig_sum, per_slice, xp, fp, floor, bucket, x0, inv_h):
    # Eq. 2 difference -> scale -> match likelihood lookup. Exact shortcut: every alignment's
    # L1 norm is >= |sum(obs) - sum(sig)|, so past the last knot (L = floor) skip Eq. 2.
    scale = max(obs.size, sig.size, 1) if per_slice else 1
    if abs(obs_sum - sig_sum) >= xp[xp.size - 1] * scale:
        return floor
    d = _aligned_l1(obs, sig) / scale
    return _lookup_one(d, xp, fp, floor, bucket, x0, inv_h)


@numba.njit(cache=True, parallel=True, fastmath=FASTMATH)
def _emission_all(obs, values, offsets, sums, per_slice, xp, fp, floor, bucket, x0, inv_h, out):
    obs_sum = obs.sum()
    for j in numba.prange(offsets.size - 1):
        sig = values[offsets[j] : offsets[j + 1]]
        out[j] = _emit_one(obs, obs_sum, sig, sums[j], per_slice, xp, fp, floor, bucket, x0, inv_h)


@numba.njit(cache=True, parallel=True, fastmath=FASTMATH)
def _emission_subset(
    obs, values, offsets, sums, trees, per_slice, xp, fp, floor, bucket, x0, inv_h, out
):
    obs_sum = obs.sum()
    for m in numba.prange(trees.size):
        j = trees[m]
        sig = values[offsets[j] : offsets[j + 1]]
        out[m] = _emit_one(obs, obs_sum, sig, sums[j], per_slice, xp, fp, floor, bucket, x0, inv_h)


def _gears(gear: np.ndarray | None, n: int) -> list[int | None]:
    if gear is None:
        return [None] * n
    g = np.asarray(gear).ravel()
    if g.shape != (n,):
        raise ValueError(f"gear must be ({n},)")
    return [int(x) if x != 0 else None for x in g]


def localise_online_batch(
    map_sigs: Signatures,
    row_starts: np.ndarray,
    observations: Signatures,
    likelihood: MatchLikelihood,
    cfg: LocaliserConfig | None = None,
    gear: np.ndarray | None = None,
    start_row_prior: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Filtered best tree per observation (the online localiser run over a sequence).

    Parameters
    ----------
    map_sigs : Signatures
        N map signatures.
    row_starts : (R,) int
    observations : Signatures
        K observed signatures in observation order.
    likelihood : MatchLikelihood
    cfg : LocaliserConfig
    gear : (K,) int, optional
        +1 forward, -1 reverse, 0 unknown, per observation (MIRRORED only).
    start_row_prior : (R,) float, optional

    Returns
    -------
    best : (K,) int64
        Most probable map tree at each step given the observations so far.
    probability : (K,) float64
        Its filtered probability.
    """
    loc = OnlineLocaliser(map_sigs, row_starts, likelihood, cfg, start_row_prior)
    k = len(observations)
    best = np.empty(k, dtype=np.int64)
    prob = np.empty(k)
    for t, g in enumerate(_gears(gear, k)):
        r = loc.step(observations[t], g)
        best[t] = r.best_tree
        prob[t] = r.probability
    return best, prob


def localise_offline(
    map_sigs: Signatures,
    row_starts: np.ndarray,
    observations: Signatures,
    likelihood: MatchLikelihood,
    cfg: LocaliserConfig | None = None,
    gear: np.ndarray | None = None,
    start_row_prior: np.ndarray | None = None,
    return_states: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """Offline localisation by forward-backward (smoothing), paper 3.3.

    Parameters are those of :func:`localise_online_batch`; ``return_states`` returns the best
    *state* (``tree`` or ``N + tree`` for MIRRORED reverse states) instead of the best tree.

    Returns
    -------
    best : (K,) int64
        Most probable map tree (or state) per observation given the whole sequence.
    probability : (K,) float64
        Its smoothed probability (summed over directions for a tree).

    Notes
    -----
    Holds the (K, S) filtered table (8 K S bytes); emissions are recomputed on the backward
    pass rather than stored.
    """
    model = MapModel(map_sigs, row_starts, likelihood, cfg, start_row_prior)
    k = len(observations)
    gears = _gears(gear, k)

    def emission(t: int) -> np.ndarray:
        return model.emission(observations[t], gears[t])

    groups = None if return_states else model.n_trees
    best, prob, _ = forward_backward_best(
        model.start, emission, k, model.transition, n_groups=groups
    )
    return best, prob
