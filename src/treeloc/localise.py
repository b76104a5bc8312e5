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
from typing import TYPE_CHECKING

import numba
import numpy as np

from treeloc._kernels import FASTMATH, aligned_l1, lookup_one, segment_reduce, sized_kernel
from treeloc.config import Direction, DirectionModel, LocaliserConfig, Mode, MotionModel
from treeloc.errors import InputError
from treeloc.hmm import (
    BandTransition,
    FilterStep,
    MotionWeights,
    TransitionKind,
    filter_step,
    forward_backward_best,
)
from treeloc.likelihood import DifferenceScale, MatchLikelihood
from treeloc.signatures import Signatures

if TYPE_CHECKING:
    from treeloc.pipeline import SurveyTrees
    from treeloc.treemap import TreeMap

__all__ = [
    "Direction",
    "DirectionModel",
    "LocaliserConfig",
    "MapModel",
    "Matches",
    "Mode",
    "MotionModel",
    "OnlineLocaliser",
    "StepResult",
    "direction_model",
    "localise",
    "localise_offline",
    "localise_online",
    "localise_trees",
    "motion_weights",
]


def motion_weights(cfg: LocaliserConfig) -> MotionWeights:
    """The hmm-level motion weights of a localiser config."""
    return MotionWeights(
        p_self=cfg.p_self,
        p_next=cfg.p_next,
        p_skip=cfg.p_skip,
        skip_decay=cfg.skip_decay,
        max_skip=cfg.max_skip,
        p_turn=cfg.p_turn,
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
            kind, np.asarray(row_starts), self.n_trees, motion_weights(self.cfg)
        )
        self.n_blocks = self.transition.n_blocks
        self.n_states = self.transition.n_states
        self.floor = max(float(likelihood.floor), float(self.cfg.likelihood_floor))
        # per-tree signature sums: a lower bound of Eq. 2 that skips hopeless trees exactly
        self.map_sums = segment_reduce(map_sigs.values, map_sigs.offsets, False)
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
        if trees is None:
            _emission_all.sized(out.size)(obs, v, o, sums, per_slice, *args, out)
        else:
            _emission_subset.sized(out.size)(obs, v, o, sums, trees, per_slice, *args, out)

    def allowed_states(self, gear: int | None) -> tuple[int, int] | None:
        """State range ``[lo, hi)`` open under a known gear (None: every state)."""
        fwd, rev = self._allowed_blocks(gear)
        if fwd and rev:
            return None
        return (0, self.n_trees) if fwd else (self.n_trees, self.n_states)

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
        self.last: FilterStep | None = None
        self.log_likelihood = 0.0
        self.n_steps = 0
        self.last_support = self.model.n_states

    @classmethod
    def from_map(
        cls,
        tree_map: TreeMap,
        direction_model: DirectionModel = DirectionModel.MIRRORED,
        start_row: int | None = None,
        cfg: LocaliserConfig | None = None,
    ) -> OnlineLocaliser:
        """A live localiser over a map's trees (``start_row``: its ``row_id``; None: kidnapped)."""
        base = cfg or tree_map.config.localisation
        lcfg = base.model_copy(update={"direction": DirectionModel(direction_model)})
        prior = _start_row_prior(tree_map, start_row)
        return cls(tree_map.height_signature, tree_map.row_starts, tree_map.likelihood, lcfg, prior)

    @property
    def alpha(self) -> np.ndarray | None:
        """(S,) the current filtered distribution, None before the first step."""
        return None if self.last is None else self.last.alpha

    def reset(self) -> None:
        """Forget the belief (back to the start prior)."""
        self.last = None
        self.log_likelihood = 0.0
        self.n_steps = 0

    def step(self, obs_signature: np.ndarray, gear: int | None = None) -> StepResult:
        """Assimilate one observed signature (L,); gear +1 / -1 / None (unknown)."""
        m = self.model
        obs = np.ascontiguousarray(obs_signature, dtype=np.float64)
        # dropped predicted mass <= prune_mass (module docstring)
        step = filter_step(
            self.last,
            m.start,
            m.transition,
            lambda states: (
                m.emission(obs, gear) if states is None else m.emission_subset(obs, states, gear)
            ),
            allowed=m.allowed_states(gear),
            prune_below=m.cfg.prune_mass / m.n_states,
            t=self.n_steps,
        )
        self.last = step
        self.last_support = m.n_states if step.support is None else int(step.support.size)
        self.log_likelihood += step.log_scale
        self.n_steps += 1
        best_tree, p_tree, best_state = self._best(step.alpha, step.support)
        view = step.alpha.view()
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
    d = aligned_l1(obs, sig) / scale
    return lookup_one(d, xp, fp, floor, bucket, x0, inv_h)


@sized_kernel(fastmath=FASTMATH)
def _emission_all(obs, values, offsets, sums, per_slice, xp, fp, floor, bucket, x0, inv_h, out):
    obs_sum = obs.sum()
    for j in numba.prange(offsets.size - 1):
        sig = values[offsets[j] : offsets[j + 1]]
        out[j] = _emit_one(obs, obs_sum, sig, sums[j], per_slice, xp, fp, floor, bucket, x0, inv_h)


@sized_kernel(fastmath=FASTMATH)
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


@dataclass(frozen=True)
class Matches:
    """The map tree matched to each observation (paper 3.3).

    Attributes
    ----------
    tree : (K,) int64
        Most probable map tree (index into the map's trees) per observation, summed over the
        directions of travel for the mirrored model.
    probability : (K,) float64
        Its posterior: filtered (online) or smoothed (offline).
    state : (K,) int64
        Most probable state: ``tree``, or ``N + tree`` for a reverse (mirrored) state.
    n_trees : int
        N, trees in the map.
    mode : Mode
    """

    tree: np.ndarray
    probability: np.ndarray
    state: np.ndarray
    n_trees: int
    mode: Mode

    def __len__(self) -> int:
        return int(self.tree.shape[0])

    @property
    def reversed(self) -> np.ndarray:
        """(K,) bool: the best state is a reverse (mirrored) state."""
        return self.state >= self.n_trees

    @classmethod
    def empty(cls, n_trees: int, mode: Mode) -> Matches:
        z = np.zeros(0, dtype=np.int64)
        return cls(z, np.zeros(0), z.copy(), int(n_trees), Mode(mode))


def localise_online(
    map_sigs: Signatures,
    row_starts: np.ndarray,
    observations: Signatures,
    likelihood: MatchLikelihood,
    cfg: LocaliserConfig | None = None,
    gear: np.ndarray | None = None,
    start_row_prior: np.ndarray | None = None,
) -> Matches:
    """Online localisation by filtering: the :class:`OnlineLocaliser` run over a sequence.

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
    Matches
        Filtered: each match from the observations up to it.
    """
    loc = OnlineLocaliser(map_sigs, row_starts, likelihood, cfg, start_row_prior)
    k = len(observations)
    best = np.empty(k, dtype=np.int64)
    state = np.empty(k, dtype=np.int64)
    prob = np.empty(k)
    for t, g in enumerate(_gears(gear, k)):
        r = loc.step(observations[t], g)
        best[t] = r.best_tree
        state[t] = r.best_state
        prob[t] = r.probability
    return Matches(best, prob, state, loc.model.n_trees, Mode.ONLINE)


def localise_offline(
    map_sigs: Signatures,
    row_starts: np.ndarray,
    observations: Signatures,
    likelihood: MatchLikelihood,
    cfg: LocaliserConfig | None = None,
    gear: np.ndarray | None = None,
    start_row_prior: np.ndarray | None = None,
) -> Matches:
    """Offline localisation by forward-backward (smoothing), paper 3.3.

    Parameters are those of :func:`localise_online`. Returns smoothed :class:`Matches`.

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

    res = forward_backward_best(model.start, emission, k, model.transition, n_groups=model.n_trees)
    return Matches(res.best, res.probability, res.best_state, model.n_trees, Mode.OFFLINE)


def localise(
    mode: Mode,
    map_sigs: Signatures,
    row_starts: np.ndarray,
    observations: Signatures,
    likelihood: MatchLikelihood,
    cfg: LocaliserConfig | None = None,
    gear: np.ndarray | None = None,
    start_row_prior: np.ndarray | None = None,
) -> Matches:
    """Online (filtering) or offline (smoothing) localisation: the one switch between them."""
    run = localise_online if Mode(mode) is Mode.ONLINE else localise_offline
    if len(observations) == 0:
        return Matches.empty(len(map_sigs), Mode(mode))
    return run(map_sigs, row_starts, observations, likelihood, cfg, gear, start_row_prior)


def direction_model(model: MotionModel, direction: Direction) -> DirectionModel:
    """The map HMM for a motion model and a known/unknown direction of travel.

    ``MIRRORED`` (ours) always; ``PAPER``: directed when the direction is known, undirected when
    not.
    """
    if MotionModel(model) is MotionModel.MIRRORED:
        return DirectionModel.MIRRORED
    return (
        DirectionModel.DIRECTED
        if Direction(direction) is Direction.KNOWN
        else DirectionModel.UNDIRECTED
    )


def localise_trees(
    tree_map: TreeMap,
    query: SurveyTrees,
    mode: Mode = Mode.OFFLINE,
    direction: Direction = Direction.KNOWN,
    model: MotionModel = MotionModel.MIRRORED,
    start_row: int | None = None,
    cfg: LocaliserConfig | None = None,
) -> Matches:
    """Match a mapped query survey's trees to a map (paper 3.3): the localisation policy.

    Parameters
    ----------
    tree_map : TreeMap
        The map (its trees are the states, its likelihood the emission).
    query : SurveyTrees
        The query survey's trees (:func:`treeloc.pipeline.map_survey`), in observation order.
    mode : Mode
        ONLINE (filtering) or OFFLINE (smoothing).
    direction : Direction
        KNOWN: with the mirrored model, the gear (forward / reverse) of each query pass, read
        from its trajectory, selects the half of the states; UNKNOWN: both halves are open
        (the paper's undirected model with ``model=PAPER``).
    model : MotionModel
        MIRRORED (ours) or PAPER (directed / undirected), see :func:`direction_model`.
    start_row : int, optional
        ``row_id`` of the map row the vehicle starts in; default: anywhere (kidnapped).
    cfg : LocaliserConfig, optional
        Motion parameters; default: the map's stored config.

    Returns
    -------
    Matches
    """
    base = cfg or tree_map.config.localisation
    chosen = direction_model(model, direction)
    lcfg = base.model_copy(update={"direction": chosen})
    obs = query.trees.height_signature
    if tree_map.n_trees == 0:
        raise InputError(str(tree_map.provenance.get("path", "map")), "the map holds no trees")
    gear = None
    if chosen is DirectionModel.MIRRORED and Direction(direction) is Direction.KNOWN:
        gear_of_pass = {p.row.row_id: p.row.gear for p in query.passes}
        gear = np.array([gear_of_pass[int(r)] for r in query.trees.row_id], dtype=np.int64)
    prior = None
    if start_row is not None:
        map_rows = tree_map.trees.row_id[tree_map.row_starts]
        if start_row not in set(map_rows.tolist()):
            raise InputError(
                "--start-row",
                f"map has no row {start_row} (rows: {map_rows.min()}..{map_rows.max()})",
            )
        prior = (map_rows == start_row).astype(np.float64)
    return localise(
        mode,
        tree_map.height_signature,
        tree_map.row_starts,
        obs,
        tree_map.likelihood,
        lcfg,
        gear=gear,
        start_row_prior=prior,
    )


def _start_row_prior(tree_map: TreeMap, start_row: int | None) -> np.ndarray | None:
    """(R,) prior over the map's rows putting all mass on row ``start_row`` (a ``row_id``)."""
    if start_row is None:
        return None
    map_rows = tree_map.trees.row_id[tree_map.row_starts]
    if start_row not in set(map_rows.tolist()):
        raise InputError(
            "--start-row", f"map has no row {start_row} (rows: {map_rows.min()}..{map_rows.max()})"
        )
    return (map_rows == start_row).astype(np.float64)
