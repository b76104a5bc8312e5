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

Row transitions (:class:`Transitions`):

* PAPER: the mass that runs past a row end is spread evenly over every row entry of the map
  (the band's rank-one term); after a turn the filter must find its row again from the trees.
* TURN (ours, the default): at the first tree of a new query row pass the band is replaced by a
  jump (:class:`treeloc.hmm.Jump`, here :class:`TurnJump`) built from the turn's odometry: the
  displacement from the last tree of the pass left to the first tree of the pass entered,
  along and across the heading of the pass left, and the heading change (:class:`Turn`), all
  measured in the query's own frame (relative motion only, never its absolute coordinates).
  From a state (map tree i in row r) the vehicle is predicted at ``trunk_i + R(yaw_r) d`` with
  heading ``yaw_r + dyaw``; every map tree j near that point gets the weight
  ``exp(-q / 2)``, ``q = (df / s_along)^2 + (dl / s_lat)^2 + (dyaw_j / s_yaw)^2`` (residuals of
  j's trunk and row heading, in the frame of ``yaw_r``; ``q <= cutoff^2``), split evenly over
  the two directions of the mirrored model. The odometry is an observation of the turn, as the
  in-row advance is of a move: ``exp(-q / 2)`` is its likelihood (at most 1), so a state keeps
  ``(1 - turn_floor) min(1, sum_j exp(-q_j / 2))`` of its mass on those trees (normalised only
  when several trees fit at once) and exactly ``turn_floor`` spread evenly over the row entries,
  so no entry is ever ruled out; the rest is lost (a sub-stochastic step, ``Jump.entry_share``).
  A state from which the turn leads to no map tree (the odometry contradicts it) keeps only the
  floor: with the direction unknown, the other side of the same line driven in reverse gear
  sees the same trees in the same order, and only the turn's geometry tells it from the truth.
  Comparing trunk with
  trunk (rather than path ends) makes the weights independent of how far each driver went
  into the headland; a partial row, a missed end tree or reversing along the same side are
  the same rule. Between two trees of the same pass the vehicle cannot have left its row: the
  band's moves past a row end stop at the end tree (``BandTransition.clamp_ends``) instead of
  being spread over the map. Without map geometry, or when pass changes are not known (no
  turns given), the PAPER spread is used.

Online pruning (ours, exact up to a stated bound; :mod:`treeloc.hmm`): a step asks the emission
only of the predicted states that matter, largest first, and drops the rest once it could hold
at most ``prune_mass`` of the posterior: each step's posterior is within ``prune_mass`` of the
exact update in total variation (``StepResult.tv_bound``). Once the belief is concentrated a
step costs O(support): nothing per step touches every state; the pending row-end spread (the
floor of a turn, the paper's spread) is one term, dropped unseen when it is light enough;
otherwise the emissions of its entries are read in one sweep of a compact copy of the entry
trees' signatures (:meth:`MapModel.entry_emission`, O(entries), a few ms at 10^6 trees) and only
the entries the observation does not rule out become states.
``prune_mass = 0`` gives the exact filter. Offline smoothing holds O(sqrt(K) S) floats
(:func:`treeloc.hmm.smooth`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import TYPE_CHECKING

import numba
import numpy as np

from treeloc._kernels import FASTMATH, aligned_l1, lookup_one, segment_reduce, sized_kernel
from treeloc.config import (
    Direction,
    DirectionModel,
    LocaliserConfig,
    Mode,
    MotionModel,
    Transitions,
)
from treeloc.errors import InputError
from treeloc.hmm import (
    BandTransition,
    EntryEmission,
    FilterStep,
    FilterWorkspace,
    MotionWeights,
    StepJump,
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
    "MapGeometry",
    "MapModel",
    "Matches",
    "Mode",
    "MotionModel",
    "OnlineLocaliser",
    "StepResult",
    "Transitions",
    "Turn",
    "TurnJump",
    "direction_model",
    "localise",
    "localise_offline",
    "localise_online",
    "localise_trees",
    "motion_weights",
    "survey_advances",
    "survey_tree_yaw",
    "survey_turns",
    "tree_advances",
    "tree_turns",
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
class Turn:
    """The vehicle's relative motion from one observed tree to the next across a row pass change.

    Measured in the query's own (odometry) frame: only differences of its coordinates.

    Attributes
    ----------
    forward_m : float
        Displacement from the trunk of the last tree of the pass left to the trunk of the first
        tree of the pass entered, along the heading (yaw) of the pass left, metres.
    left_m : float
        The same displacement to the left of that heading (counter-clockwise normal), metres.
    yaw_change_rad : float
        Heading of the pass entered minus heading of the pass left, wrapped to (-pi, pi].
    """

    forward_m: float
    left_m: float
    yaw_change_rad: float

    @classmethod
    def between(
        cls, xy_from: np.ndarray, yaw_from: float, xy_to: np.ndarray, yaw_to: float
    ) -> Turn:
        """The turn from trunk ``xy_from`` (2,) on a pass of heading ``yaw_from`` to ``xy_to``."""
        d = np.asarray(xy_to, dtype=np.float64) - np.asarray(xy_from, dtype=np.float64)
        c, s = np.cos(yaw_from), np.sin(yaw_from)
        return cls(
            float(c * d[0] + s * d[1]), float(-s * d[0] + c * d[1]), float(_wrap(yaw_to - yaw_from))
        )


def _wrap(a: float | np.ndarray) -> float | np.ndarray:
    """Angle(s) wrapped to (-pi, pi]."""
    w = np.pi - np.mod(np.pi - np.asarray(a, dtype=np.float64), 2 * np.pi)
    return float(w) if np.ndim(w) == 0 else w


def survey_turns(query: SurveyTrees) -> list[Turn | None]:
    """Per observed tree of a query: its :class:`Turn` if it is the first tree of a new row pass.

    See :func:`tree_turns`; each tree's heading is the vehicle's where its pass's path passes
    it (:func:`treeloc.rows.path_yaw_near`: along a curved row, the local heading).
    """
    return tree_turns(query.trees.row_id, query.trees.x, query.trees.y, survey_tree_yaw(query))


def survey_tree_yaw(query: SurveyTrees) -> np.ndarray:
    """(K,) the vehicle's yaw (query frame, radians) where it passed each of a query's trees."""
    from treeloc.rows import path_yaw_near

    trees = query.trees
    yaw = np.zeros(trees.x.shape[0])
    for p in query.passes:
        sel = np.flatnonzero(trees.row_id == p.row.row_id)
        xy = np.column_stack([trees.x[sel], trees.y[sel]])
        yaw[sel] = path_yaw_near(p.row.path_xy, p.row.gear, xy)
    return yaw


def tree_turns(
    pass_id: np.ndarray, x: np.ndarray, y: np.ndarray, heading: Mapping[int, float] | np.ndarray
) -> list[Turn | None]:
    """Turns of a sequence of observed trees.

    Parameters
    ----------
    pass_id : (K,) int
        Row pass of each observed tree, in observation order.
    x, y : (K,) float
        Trunk positions in the query's own frame (only their differences are used).
    heading : mapping pass id -> float, or (K,) float
        Heading (yaw) of each pass, or of the vehicle at each tree, radians, in the same frame.

    Returns
    -------
    list of K Turn or None
        At each tree whose pass differs from the previous tree's: the turn from that previous
        tree (the last of the pass left) to it; None elsewhere and for the first tree.
    """
    rid = np.asarray(pass_id)
    out: list[Turn | None] = [None] * rid.size
    for t in np.flatnonzero(rid[1:] != rid[:-1]) + 1:
        if isinstance(heading, np.ndarray):
            h_from, h_to = float(heading[t - 1]), float(heading[t])
        else:
            h_from, h_to = heading[int(rid[t - 1])], heading[int(rid[t])]
        out[t] = Turn.between(np.array([x[t - 1], y[t - 1]]), h_from, np.array([x[t], y[t]]), h_to)
    return out


def survey_advances(query: SurveyTrees) -> np.ndarray:
    """Per observed tree of a query: the odometry along its row pass from the previous tree.

    See :func:`tree_advances`; the heading at each tree as for :func:`survey_turns`.
    """
    trees = query.trees
    return tree_advances(trees.row_id, trees.x, trees.y, survey_tree_yaw(query))


def tree_advances(
    pass_id: np.ndarray, x: np.ndarray, y: np.ndarray, heading: Mapping[int, float] | np.ndarray
) -> np.ndarray:
    """In-row odometry of a sequence of observed trees.

    Parameters are those of :func:`tree_turns`.

    Returns
    -------
    (K,) float64
        At each tree on the same pass as the previous tree: the distance from that tree's
        trunk to this one's along the heading (the pass's, or the circular mean of the two
        trees' headings; metres, >= 0: the sign of the travel is the gear's business); NaN at
        the first tree and at the first tree of each pass.
    """
    rid = np.asarray(pass_id)
    out = np.full(rid.size, np.nan)
    if rid.size < 2:
        return out
    same = np.flatnonzero(rid[1:] == rid[:-1]) + 1
    if isinstance(heading, np.ndarray):
        h = np.asarray(heading, dtype=np.float64)
        yaw = np.arctan2(
            np.sin(h[same]) + np.sin(h[same - 1]), np.cos(h[same]) + np.cos(h[same - 1])
        )
    else:
        yaw = np.array([heading[int(r)] for r in rid[same]], dtype=np.float64)
    dx = np.asarray(x, dtype=np.float64)[same] - np.asarray(x, dtype=np.float64)[same - 1]
    dy = np.asarray(y, dtype=np.float64)[same] - np.asarray(y, dtype=np.float64)[same - 1]
    out[same] = np.abs(np.cos(yaw) * dx + np.sin(yaw) * dy)
    return out


@dataclass(frozen=True)
class MapGeometry:
    """Where the map's trees are: what turn transitions compare a turn's odometry with.

    Attributes
    ----------
    trunk_xy : (N, 2) float64
        Trunk position of every map tree (state order), map frame, metres.
    row_yaw : (R,) float64
        Heading (vehicle yaw) of each row of the map HMM (its row pass), radians.
    tree_yaw : (N,) float64, optional
        The vehicle's yaw where its pass passed each tree (along a curved row, the local
        heading); where given it is used instead of the row's.
    """

    trunk_xy: np.ndarray
    row_yaw: np.ndarray
    tree_yaw: np.ndarray | None = None

    def yaw_of(self, tree: np.ndarray, row_of: np.ndarray) -> np.ndarray:
        """The heading at map trees ``tree`` (any shape), each in row ``row_of[tree]``."""
        if self.tree_yaw is not None:
            return self.tree_yaw[tree]  # type: ignore[no-any-return]
        return self.row_yaw[row_of[tree]]  # type: ignore[no-any-return]

    @classmethod
    def from_map(cls, tree_map: TreeMap) -> MapGeometry:
        """The geometry of a :class:`~treeloc.treemap.TreeMap` (its trees' trunks, passes' yaw)."""
        trees = tree_map.trees
        yaw_of = dict(
            zip(tree_map.rows.row_id.tolist(), tree_map.rows.heading.tolist(), strict=True)
        )
        rows = trees.row_id[tree_map.row_starts]
        tree_yaw = None
        paths = tree_map.rows.paths
        if len(paths) == len(tree_map.rows):
            from treeloc.rows import path_yaw_near

            tree_yaw = np.zeros(len(trees))
            for r, gear, path in zip(
                tree_map.rows.row_id.tolist(), tree_map.rows.gear.tolist(), paths, strict=True
            ):
                sel = np.flatnonzero(trees.row_id == r)
                xy = np.column_stack([trees.x[sel], trees.y[sel]])
                path = np.asarray(path, dtype=np.float64).reshape(-1, 2)
                tree_yaw[sel] = (
                    path_yaw_near(path, int(gear), xy) if path.shape[0] >= 2 else yaw_of[r]
                )
        return cls(
            np.column_stack([trees.x, trees.y]).astype(np.float64),
            np.array([yaw_of[int(r)] for r in rows], dtype=np.float64),
            tree_yaw,
        )


class TurnJump:
    """The jump of one turn over a map (module docstring, "Row transitions"): a :class:`Jump`.

    Parameters
    ----------
    model : MapModel
        The map HMM (its geometry, rows, blocks, config).
    turn : Turn
    """

    #: nearest map trees looked at around a predicted position
    NEIGHBOURS = 16
    #: the floor is a fixed share of every source (:attr:`treeloc.hmm.Jump.entry_share`)
    entry_share: float | None
    #: sources per KD-tree query batch (bounds the temporaries of a dense step)
    CHUNK = 65_536

    def __init__(self, model: MapModel, turn: Turn) -> None:
        if model.geometry is None:
            raise ValueError("turn transitions need the map's geometry")
        self.model = model
        self.turn = turn
        self.entry_share = float(model.cfg.turn_floor)

    def weights(self, states: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """CSR jump weights of ``states`` (M,) (see :meth:`treeloc.hmm.Jump.weights`)."""
        states = np.asarray(states, dtype=np.int64)
        parts = [
            self._weights(states[a : a + self.CHUNK]) for a in range(0, states.size, self.CHUNK)
        ]
        if not parts:
            return np.zeros(1, dtype=np.int64), np.zeros(0, np.int64), np.zeros(0)
        ptrs, tgts, ws = zip(*parts, strict=True)
        shift = np.cumsum([0] + [int(p[-1]) for p in ptrs[:-1]])
        indptr = np.concatenate(
            [ptrs[0][:1]] + [p[1:] + o for p, o in zip(ptrs, shift, strict=True)]
        )
        return indptr, np.concatenate(tgts), np.concatenate(ws)

    def _weights(self, states: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        m = self.model
        geo = m.geometry
        assert geo is not None
        cfg = m.cfg
        n = m.n_trees
        tree = states % n
        yaw = geo.yaw_of(tree, m.transition.row_of)
        c, s = np.cos(yaw), np.sin(yaw)
        f, lt = self.turn.forward_m, self.turn.left_m
        pred = geo.trunk_xy[tree] + np.column_stack([c * f - s * lt, s * f + c * lt])
        s_f, s_l = cfg.turn_along_sigma_m, cfg.turn_lateral_sigma_m
        s_y = np.deg2rad(cfg.turn_heading_sigma_deg)
        cut = cfg.turn_cutoff_sigma
        k = min(self.NEIGHBOURS, n)
        _dist, nbr = m.trunk_tree.query(pred, k=k, distance_upper_bound=cut * max(s_f, s_l))
        nbr = np.asarray(nbr).reshape(states.size, k)
        ok = nbr < n
        j = np.where(ok, nbr, 0)
        rel = geo.trunk_xy[j] - pred[:, None, :]
        d_f = (c[:, None] * rel[..., 0] + s[:, None] * rel[..., 1]) / s_f
        d_l = (-s[:, None] * rel[..., 0] + c[:, None] * rel[..., 1]) / s_l
        d_y = _wrap(geo.yaw_of(j, m.transition.row_of) - (yaw + self.turn.yaw_change_rad)[:, None])
        q = d_f**2 + d_l**2 + (d_y / s_y) ** 2
        ok &= q <= cut * cut
        g = np.where(ok, np.exp(-0.5 * np.where(ok, q, 0.0)), 0.0)
        # the odometry's likelihood, normalised only where several trees fit (sum > 1)
        total = np.maximum(g.sum(axis=1, keepdims=True), 1.0)
        w = g / total * (1.0 - cfg.turn_floor)
        w /= m.n_blocks  # the tree's weight split evenly over its directions of travel
        rows, cols = np.nonzero(ok)
        tgt = j[rows, cols]
        wt = w[rows, cols]
        if m.n_blocks == 2:
            rows = np.repeat(rows, 2)
            tgt = np.stack([tgt, tgt + n], axis=1).ravel()
            wt = np.repeat(wt, 2)
        indptr = np.zeros(states.size + 1, dtype=np.int64)
        np.cumsum(np.bincount(rows, minlength=states.size), out=indptr[1:])
        return indptr, tgt.astype(np.int64), wt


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
    support : (M,) int64 or None
        States where the filtered posterior may be non-zero (None: all of them).
    values : (M,) or (S,) float64
        The filtered posterior on ``support`` (read-only).
    n_states : int
        S.
    tv_bound : float
        Bound on this step's total-variation distance from the exact Bayes update of the same
        prior, from pruning (0 when exact).
    """

    best_tree: int
    probability: float
    best_state: int
    reversed: bool
    support: np.ndarray | None
    values: np.ndarray
    n_states: int
    tv_bound: float = 0.0

    @cached_property
    def posterior(self) -> np.ndarray:
        """(S,) float64, read-only: the filtered distribution as a dense vector (built on use)."""
        if self.support is None:
            out = self.values.view()
        else:
            out = np.zeros(self.n_states)
            out[self.support] = self.values
        out.flags.writeable = False
        return out


class MapModel:
    """The map HMM: transition operator, start prior, emission and turn jumps (paper 3.3).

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
    geometry : MapGeometry, optional
        The map's tree positions and row headings; needed for TURN transitions.
    """

    def __init__(
        self,
        map_sigs: Signatures,
        row_starts: np.ndarray,
        likelihood: MatchLikelihood,
        cfg: LocaliserConfig | None = None,
        start_row_prior: np.ndarray | None = None,
        geometry: MapGeometry | None = None,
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
        if geometry is not None:
            n_rows = self.transition.row_bounds.size - 1
            if (
                geometry.trunk_xy.shape != (self.n_trees, 2)
                or geometry.row_yaw.shape != (n_rows,)
                or (geometry.tree_yaw is not None and geometry.tree_yaw.shape != (self.n_trees,))
            ):
                raise ValueError(
                    f"geometry must hold ({self.n_trees}, 2) trunks and ({n_rows},) row headings"
                )
        self.geometry = geometry
        _ = self._entry_table  # built with the model, not on the first row end
        if self.uses_turns:
            _ = self.trunk_tree  # built with the model, not on the first turn

    @cached_property
    def trunk_tree(self):  # type: ignore[no-untyped-def]
        """KD-tree over the trunk positions (built on first use)."""
        from scipy.spatial import cKDTree

        assert self.geometry is not None
        return cKDTree(self.geometry.trunk_xy)

    @property
    def uses_turns(self) -> bool:
        """TURN transitions are configured and the map's geometry is known."""
        return self.cfg.transitions is Transitions.TURN and self.geometry is not None

    @cached_property
    def pass_transition(self) -> BandTransition:
        """The band of a step known to stay in its row pass (TURN): row ends clamped."""
        return self.transition.with_clamped_ends()

    def step_transition(
        self, turn: Turn | None, in_pass: bool, advance_m: float | None = None
    ) -> tuple[BandTransition, StepJump | None]:
        """The transition into a step: (band, jump or None).

        TURN: a ``turn`` (the step starts a new row pass) gives its :class:`TurnJump`; a step
        known to stay in its pass (``in_pass``) the clamped band, weighted by the in-row
        odometry ``advance_m`` when it is known (:meth:`advance_transition`); otherwise, and with
        PAPER, the band with the paper's even row-end spread.
        """
        if self.cfg.transitions is not Transitions.TURN:
            return self.transition, None
        if turn is not None:
            if self.geometry is None:
                raise ValueError("turn transitions need the map's geometry (MapGeometry)")
            return self.transition, TurnJump(self, turn)
        if not in_pass:
            return self.transition, None
        if (
            advance_m is not None
            and np.isfinite(advance_m)
            and self.geometry is not None
            and self.cfg.advance_sigma_m > 0
        ):
            return self.pass_transition, self.advance_transition(advance_m)
        return self.pass_transition, None

    def advance_transition(self, advance_m: float) -> BandTransition:
        """The clamped band of an in-row step whose odometry ``advance_m`` is known.

        Each move from tree i to tree j of the row (next, a skip, staying on a split tree) is
        weighted by the likelihood of the odometry from the last observed trunk given the map's
        distance between the two trunks, ``floor + (1 - floor) exp(-(a - d)^2 / 2 sigma^2)``
        (``advance_sigma_m``, ``advance_floor``): the odometry is an observation of the move as
        the signature is of the tree, so a 2-tree skip needs about twice the tree spacing
        travelled, a map gap of a missing tree is one move of twice the spacing, and uneven
        planting localises even trees that look alike. The floor keeps every move possible (a
        trunk estimate metres off, a split or merged tree).
        """
        assert self.geometry is not None
        return self.pass_transition.with_advance(
            self.geometry.trunk_xy, advance_m, self.cfg.advance_sigma_m, self.cfg.advance_floor
        )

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
        sigs = self.map_sigs
        self._emit_from(sigs.values, sigs.offsets, self.map_sums, obs, trees, out)

    def _emit_from(
        self,
        v: np.ndarray,
        o: np.ndarray,
        sums: np.ndarray,
        obs: np.ndarray,
        trees: np.ndarray | None,
        out: np.ndarray,
    ) -> None:
        # emissions of the signatures (v, o) (with their sums): all, or the `trees` only
        lik = self.likelihood
        per_slice = lik.scale is DifferenceScale.PER_SLICE
        args = (lik.d, lik.value, self.floor, *lik.index)
        if trees is None:
            _emission_all.sized(out.size)(obs, v, o, sums, per_slice, *args, out)
        else:
            kernel = _emission_subset.sized(out.size, SUBSET_PARALLEL_MIN)
            kernel(obs, v, o, sums, trees, per_slice, *args, out)

    @cached_property
    def _entry_table(self) -> tuple[Signatures, np.ndarray, int]:
        """The entry trees' signatures in entry order (a compact copy read in one sweep), their
        sums, and the first entry of the reverse block (``len(entries)`` if none)."""
        ent = self.transition.entries
        sigs = self.map_sigs.take(ent % self.n_trees)
        split = int(np.searchsorted(ent, self.n_trees))
        return sigs, segment_reduce(sigs.values, sigs.offsets, False), split

    def entry_emission(self, obs: np.ndarray, gear: int | None = None) -> EntryEmission:
        """The emissions of ``transition.entries[a:b]`` for one observed signature (L,): equal to
        ``emission_subset(obs, entries[a:b], gear)``, read from the compact entry table (the
        entries of a 10^6-tree map are spread over its whole signature array)."""
        obs = np.ascontiguousarray(obs, dtype=np.float64)
        fwd, rev = self._allowed_blocks(gear)

        def emit(a: int, b: int) -> np.ndarray:
            sigs, sums, split = self._entry_table
            out = np.zeros(b - a)
            for allowed, lo, hi, o in (
                (fwd, a, min(b, split), obs),
                (rev, max(a, split), b, obs[::-1].copy()),
            ):
                if allowed and hi > lo:
                    off = sigs.offsets[lo : hi + 1]
                    self._emit_from(sigs.values, off, sums[lo:hi], o, None, out[lo - a : hi - a])
            return out

        return emit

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
        if self.n_blocks == 1:
            self._emit(obs, states, out)
            return out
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


#: subset emissions of at least this many trees run the parallel kernel variant
SUBSET_PARALLEL_MIN = 20_000


class OnlineLocaliser:
    """Online localisation by the forward algorithm (filtering), one observation at a time.

    Parameters are those of :class:`MapModel`. Call :meth:`step` with each observed signature
    in observation order (with the :class:`Turn` at the first tree of each new row pass).
    """

    def __init__(
        self,
        map_sigs: Signatures,
        row_starts: np.ndarray,
        likelihood: MatchLikelihood,
        cfg: LocaliserConfig | None = None,
        start_row_prior: np.ndarray | None = None,
        geometry: MapGeometry | None = None,
    ) -> None:
        self.model = MapModel(map_sigs, row_starts, likelihood, cfg, start_row_prior, geometry)
        self.workspace = FilterWorkspace(self.model.n_states)
        self._tree_acc = np.zeros(self.model.n_trees)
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
        prior = _start_row_prior(tree_map, start_row, lcfg.start_row_trust)
        return cls(
            tree_map.height_signature,
            tree_map.row_starts,
            tree_map.likelihood,
            lcfg,
            prior,
            MapGeometry.from_map(tree_map),
        )

    @property
    def alpha(self) -> np.ndarray | None:
        """(S,) the current filtered distribution, None before the first step."""
        return None if self.last is None else self.last.alpha

    def reset(self) -> None:
        """Forget the belief (back to the start prior)."""
        self.last = None
        self.log_likelihood = 0.0
        self.n_steps = 0

    def step(
        self,
        obs_signature: np.ndarray,
        gear: int | None = None,
        turn: Turn | None = None,
        in_pass: bool = False,
        advance_m: float | None = None,
    ) -> StepResult:
        """Assimilate one observed signature (L,).

        Parameters
        ----------
        obs_signature : (L,) float
        gear : +1 / -1 / None (unknown)
        turn : Turn, optional
            Given at the first tree of a new row pass: the relative motion from the previous
            observed tree (TURN transitions; ignored with PAPER).
        in_pass : bool
            The tree is on the same row pass as the previous one (TURN: the vehicle stays in
            its row, no row-end spread). Leave False when pass changes are not known: the
            row-end mass is then spread as in the paper.
        advance_m : float, optional
            With ``in_pass``: the odometry along the pass from the previous observed trunk
            (:func:`tree_advances`; TURN weights the moves by it,
            :meth:`MapModel.advance_transition`).
        """
        m = self.model
        obs = np.ascontiguousarray(obs_signature, dtype=np.float64)
        band, jump = (
            m.step_transition(turn, in_pass, advance_m)
            if self.last is not None
            else (m.transition, None)
        )
        step = filter_step(
            self.last,
            m.start,
            band,
            lambda states: (
                m.emission(obs, gear) if states is None else m.emission_subset(obs, states, gear)
            ),
            allowed=m.allowed_states(gear),
            prune_mass=m.cfg.prune_mass,
            t=self.n_steps,
            jump=jump,
            workspace=self.workspace,
            entry_emission=m.entry_emission(obs, gear),
        )
        self.last = step
        self.last_support = m.n_states if step.support is None else int(step.support.size)
        self.log_likelihood += step.log_scale
        self.n_steps += 1
        best_tree, p_tree, best_state = self._best(step)
        values = step.values.view()
        values.flags.writeable = False
        return StepResult(
            best_tree,
            p_tree,
            best_state,
            best_state >= m.n_trees,
            step.support,
            values,
            m.n_states,
            step.tv_bound,
        )

    def _best(self, step: FilterStep) -> tuple[int, float, int]:
        # a tree's posterior sums its blocks' (and the normalised posterior's sum rounds): it
        # can come out a few ulps above 1, and a probability is reported within [0, 1]
        m = self.model
        if step.support is None:
            trees = m.tree_posterior(step.values)
            best_tree = int(np.argmax(trees))
            return best_tree, min(float(trees[best_tree]), 1.0), int(np.argmax(step.values))
        best_state = int(step.support[np.argmax(step.values)])
        if m.n_blocks == 1:
            return best_state, min(float(step.values.max()), 1.0), best_state
        tree, p = _best_tree(step.support, step.values, m.n_trees, self._tree_acc)
        return int(tree), min(float(p), 1.0), best_state


@numba.njit(cache=True)
def _best_tree(support, values, n, acc):
    # the tree of highest summed (over blocks) posterior; acc (N,) is all zero before and after
    for q in range(support.size):
        acc[support[q] % n] += values[q]
    best = -1
    best_p = -1.0
    for q in range(support.size):
        j = support[q] % n
        if acc[j] > best_p:
            best_p = acc[j]
            best = j
    for q in range(support.size):
        acc[support[q] % n] = 0.0
    return best, best_p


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


def _turn_list(turns: Sequence[Turn | None] | None, n: int) -> list[Turn | None]:
    if turns is None:
        return [None] * n
    out = list(turns)
    if len(out) != n:
        raise ValueError(f"turns must hold one entry (Turn or None) per observation ({n})")
    return out


def _advance_list(advances: np.ndarray | None, n: int) -> list[float | None]:
    if advances is None:
        return [None] * n
    a = np.asarray(advances, dtype=np.float64).ravel()
    if a.size != n:
        raise ValueError(f"advances has {a.size} entries for {n} observations")
    return [float(v) if np.isfinite(v) else None for v in a]


def localise_online(
    map_sigs: Signatures,
    row_starts: np.ndarray,
    observations: Signatures,
    likelihood: MatchLikelihood,
    cfg: LocaliserConfig | None = None,
    gear: np.ndarray | None = None,
    start_row_prior: np.ndarray | None = None,
    turns: Sequence[Turn | None] | None = None,
    geometry: MapGeometry | None = None,
    advances: np.ndarray | None = None,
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
    turns : sequence of K Turn or None, optional
        The turn into each observation that starts a new row pass (:func:`survey_turns`).
    geometry : MapGeometry, optional
        Needed with ``turns`` for TURN transitions (otherwise the PAPER spread is used).
    advances : (K,) float, optional
        With ``turns``: the odometry along the pass from the previous observed trunk, NaN at
        pass starts (:func:`survey_advances`; TURN weights the in-row moves by it).

    Returns
    -------
    Matches
        Filtered: each match from the observations up to it.
    """
    loc = OnlineLocaliser(map_sigs, row_starts, likelihood, cfg, start_row_prior, geometry)
    k = len(observations)
    best = np.empty(k, dtype=np.int64)
    state = np.empty(k, dtype=np.int64)
    prob = np.empty(k)
    in_pass = turns is not None and loc.model.uses_turns
    adv = _advance_list(advances, k)
    for t, (g, turn) in enumerate(zip(_gears(gear, k), _turn_list(turns, k), strict=True)):
        r = loc.step(observations[t], g, turn if in_pass else None, in_pass, adv[t])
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
    turns: Sequence[Turn | None] | None = None,
    geometry: MapGeometry | None = None,
    advances: np.ndarray | None = None,
) -> Matches:
    """Offline localisation by forward-backward (smoothing), paper 3.3.

    Parameters are those of :func:`localise_online`. Returns smoothed :class:`Matches`.

    Notes
    -----
    Exact (no pruning). Holds O(sqrt(K) S) float64 (a checkpointed forward pass,
    :func:`treeloc.hmm.smooth`); each step's emissions are computed twice.
    """
    model = MapModel(map_sigs, row_starts, likelihood, cfg, start_row_prior, geometry)
    k = len(observations)
    gears = _gears(gear, k)
    in_pass = turns is not None and model.uses_turns
    steps = [
        model.step_transition(tr, in_pass, a)
        for tr, a in zip(_turn_list(turns, k), _advance_list(advances, k), strict=True)
    ]
    # one band for every step of the run (clamped when passes are known), jumps at pass changes
    band = model.pass_transition if in_pass else model.transition
    jumps = [j for _b, j in steps]

    def emission(t: int) -> np.ndarray:
        return model.emission(observations[t], gears[t])

    res = forward_backward_best(model.start, emission, k, band, n_groups=model.n_trees, jumps=jumps)
    prob = np.minimum(res.probability, 1.0)  # sums over blocks can round past 1
    return Matches(res.best, prob, res.best_state, model.n_trees, Mode.OFFLINE)


def localise(
    mode: Mode,
    map_sigs: Signatures,
    row_starts: np.ndarray,
    observations: Signatures,
    likelihood: MatchLikelihood,
    cfg: LocaliserConfig | None = None,
    gear: np.ndarray | None = None,
    start_row_prior: np.ndarray | None = None,
    turns: Sequence[Turn | None] | None = None,
    geometry: MapGeometry | None = None,
    advances: np.ndarray | None = None,
) -> Matches:
    """Online (filtering) or offline (smoothing) localisation: the one switch between them."""
    run = localise_online if Mode(mode) is Mode.ONLINE else localise_offline
    if len(observations) == 0:
        return Matches.empty(len(map_sigs), Mode(mode))
    return run(
        map_sigs,
        row_starts,
        observations,
        likelihood,
        cfg,
        gear,
        start_row_prior,
        turns,
        geometry,
        advances,
    )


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
    transitions: Transitions | None = None,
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
    transitions : Transitions, optional
        TURN (the query's turns against the map's tree positions) or PAPER (even spread);
        default: ``cfg.transitions``.

    Returns
    -------
    Matches
    """
    base = cfg or tree_map.config.localisation
    chosen = direction_model(model, direction)
    update: dict[str, object] = {"direction": chosen}
    if transitions is not None:
        update["transitions"] = Transitions(transitions)
    lcfg = base.model_copy(update=update)
    obs = query.trees.height_signature
    if tree_map.n_trees == 0:
        raise InputError(str(tree_map.provenance.get("path", "map")), "the map holds no trees")
    gear = None
    if chosen is DirectionModel.MIRRORED and Direction(direction) is Direction.KNOWN:
        gear_of_pass = {p.row.row_id: p.row.gear for p in query.passes}
        gear = np.array([gear_of_pass[int(r)] for r in query.trees.row_id], dtype=np.int64)
    prior = _start_row_prior(tree_map, start_row, lcfg.start_row_trust)
    turns, geometry, advances = None, None, None
    if lcfg.transitions is Transitions.TURN:
        turns, geometry = survey_turns(query), MapGeometry.from_map(tree_map)
        advances = survey_advances(query)
    return localise(
        mode,
        tree_map.height_signature,
        tree_map.row_starts,
        obs,
        tree_map.likelihood,
        lcfg,
        gear=gear,
        start_row_prior=prior,
        turns=turns,
        geometry=geometry,
        advances=advances,
    )


def _start_row_prior(
    tree_map: TreeMap, start_row: int | None, trust: float = 1.0
) -> np.ndarray | None:
    """(R,) prior over the map's rows: ``trust`` on row ``start_row`` (a ``row_id``), the rest
    spread evenly over the map's trees (rows weighted by their number of trees)."""
    if start_row is None:
        return None
    map_rows = tree_map.trees.row_id[tree_map.row_starts]
    if start_row not in set(map_rows.tolist()):
        raise InputError(
            "--start-row", f"map has no row {start_row} (rows: {map_rows.min()}..{map_rows.max()})"
        )
    given = (map_rows == start_row).astype(np.float64)
    n_in_row = np.diff(np.append(tree_map.row_starts, tree_map.n_trees)).astype(np.float64)
    return trust * given + (1.0 - trust) * n_in_row / n_in_row.sum()
