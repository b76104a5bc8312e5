"""Tree segmentation of a row side: the orchard HSMM over slices (paper 3.1).

Two models share one explicit-duration HSMM kernel (:func:`treeloc.hsmm.hsmm_viterbi`):

``Model.FOUR_STATE`` (the paper's orchard model)
    States gap, tree, boundary, small tree. Transitions (paper Fig. 3 is lost; the natural
    reading): gap -> tree | small; tree -> boundary | gap; boundary -> tree; small -> gap.
    Ours beside it: tree -> small and small -> tree directly (``p_tree_to_small_touching``,
    ``p_small_to_tree_touching``), so a replant or a stunted tree between two touching crowns
    needs no gap on either side; both 0 give the gap-only reading.
    Durations: tree ~ Gaussian around the expected tree width (truncated to
    ``[1, max_tree_width]`` slices and renormalised); small tree ~ short uniform; gap ~ uniform
    with a notable minimum (stops gap/small-tree flicker); boundary = exactly 1 slice.
    Observations (one feature per state, as the paper says): height drives gap and small tree,
    volume drives tree, and the difference of moving averages of volume (``dma``: broad minus
    narrow, positive in a local dip of volume) drives boundary.

``Model.WELLINGTON3`` (baseline of Wellington et al. 2012 [4])
    Height only, three states: gap, tree, boundary (no small tree state; the paper says its
    own model differs from [4] by using volume and by adding the small tree). Transitions as
    above without small: gap -> tree; tree -> boundary | gap; boundary -> tree. Each state's
    likelihood is a Gaussian on slice height (a boundary is a slice of intermediate height,
    the saddle between two crowns). [4] did not model gaps as uniform (the paper says so);
    we give the baseline Gaussian gap durations centred on one tree width (a missing tree)
    with a standard deviation of half a tree width. [4]'s exact parameters are not in our
    copy of the paper.

Every observation likelihood is a density on one feature (Gaussian; gamma for tree volume),
floored at ``log_likelihood_floor`` per slice (a single outlying slice cannot veto a state).
Densities are compared across features of different units (m, m^3), as in the paper, whose
likelihoods
were hand-tuned; :func:`fit_likelihoods` (ours) fits them by maximum likelihood from labelled
slices instead.

Slices in short runs without any point (scan lines farther apart than a slice) carry no
evidence (log likelihood 0 for every state, ``max_unscanned_m``).

Truth labels for fitting (slice states from a simulator's point labels) are made in
:mod:`treeloc.experiments.truth`.

Both the first and the last segment of a row are end-censored (may be cut short by the ends
of the data; the kernel then uses the duration survival function). A gap may be followed by
another gap at a fixed small cost (``log 1e-3``): gaps longer than ``gap_max_m`` then remain
possible, and runs of gap merge into one segment in the output.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from enum import IntEnum

import numpy as np
from numpy.typing import NDArray

from treeloc.config import Family, Likelihood, Model, SegmentationConfig, TreeConfig
from treeloc.hsmm import Events, hsmm_viterbi, segments_from_states
from treeloc.slices import SliceFeatures

__all__ = [
    "Family",
    "Likelihood",
    "Model",
    "SegmentationConfig",
    "Segmentation",
    "State",
    "duration_log_probs",
    "fit_likelihoods",
    "observation_log_likelihoods",
    "segment_row",
    "transition_log_probs",
    "trunk_positions",
]

_GAP_SPLIT_LOG_PROB = float(np.log(1e-3))


class State(IntEnum):
    """Hidden states of the orchard model (paper 3.1)."""

    GAP = 0
    TREE = 1
    BOUNDARY = 2
    SMALL = 3


@dataclass(frozen=True)
class Segmentation:
    """Result of :func:`segment_row`.

    Attributes
    ----------
    states : (T,) int64
        ``State`` of each slice.
    start, end : (K,) int64
        Segments as slice ranges ``[start, end)``, runs of equal state merged.
    state : (K,) int64
        ``State`` of each segment.
    log_score : float
        Joint log score of the decoded path.
    """

    states: np.ndarray
    start: np.ndarray
    end: np.ndarray
    state: np.ndarray
    log_score: float

    def trees(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The trees: tree and small-tree segments, in along-row order.

        Returns
        -------
        start, end : (M,) int64
            Slice range ``[start, end)`` of each tree.
        is_small : (M,) bool
            True for a small tree (young replant).
        """
        keep = (self.state == State.TREE) | (self.state == State.SMALL)
        return self.start[keep], self.end[keep], self.state[keep] == State.SMALL


def duration_log_probs(cfg: SegmentationConfig) -> np.ndarray:
    """Duration distributions in slices.

    Returns
    -------
    (4, Dmax) float64
        ``out[state, d-1] = log P(duration = d slices)``, rows indexed by ``State``.
    """
    d_tree = cfg.slices(cfg.max_tree_width_m)
    s_lo, s_hi = cfg.slices(cfg.small_width_min_m), cfg.slices(cfg.small_width_max_m)
    g_lo, g_hi = cfg.slices(cfg.gap_min_m), cfg.slices(cfg.gap_max_m)
    d_max = max(d_tree, s_hi, g_hi)
    d = np.arange(1, d_max + 1, dtype=np.float64)
    out = np.full((4, d_max), -np.inf)

    mu = cfg.tree_width_mean_m / cfg.slice_width_m
    sd = cfg.tree_width_std_m / cfg.slice_width_m
    tree = -0.5 * ((d[:d_tree] - mu) / sd) ** 2
    out[State.TREE, :d_tree] = tree - np.logaddexp.reduce(tree)
    out[State.BOUNDARY, 0] = 0.0
    if cfg.model is Model.FOUR_STATE:
        out[State.SMALL, s_lo - 1 : s_hi] = -np.log(s_hi - s_lo + 1)
        out[State.GAP, g_lo - 1 : g_hi] = -np.log(g_hi - g_lo + 1)
    else:
        gap = -0.5 * ((d[:g_hi] - mu) / (mu / 2.0)) ** 2
        out[State.GAP, :g_hi] = gap - np.logaddexp.reduce(gap)
    return out


def transition_log_probs(cfg: SegmentationConfig) -> tuple[np.ndarray, np.ndarray]:
    """Transition and start log probabilities, indexed by ``State``.

    Returns
    -------
    log_trans : (4, 4) float64
        ``log_trans[from, to]``; ``-inf`` where forbidden (tree <-> small where their
        probabilities are 0). The one allowed self-transition,
        gap -> gap at ``log 1e-3``, only serves gaps longer than ``gap_max_m``.
    log_start : (4,) float64
        Uniform over the states a row may start in (gap, tree, and small for the four-state
        model).
    """
    g, t, b, s = State.GAP, State.TREE, State.BOUNDARY, State.SMALL
    a = np.full((4, 4), -np.inf)
    a[g, g] = _GAP_SPLIT_LOG_PROB
    # Exits of a tree: a small tree directly (four-state model only), else boundary or gap.
    p_ts = cfg.p_tree_to_small_touching if cfg.model is Model.FOUR_STATE else 0.0
    a[t, b] = np.log1p(-p_ts) + np.log(cfg.p_tree_to_boundary)
    a[t, g] = np.log1p(-p_ts) + np.log1p(-cfg.p_tree_to_boundary)
    a[b, t] = 0.0
    start = np.full(4, -np.inf)
    if cfg.model is Model.FOUR_STATE:
        a[g, t] = np.log1p(-cfg.p_gap_to_small)
        a[g, s] = np.log(cfg.p_gap_to_small)
        with np.errstate(divide="ignore"):
            a[t, s] = np.log(p_ts)
            a[s, t] = np.log(cfg.p_small_to_tree_touching)
        a[s, g] = np.log1p(-cfg.p_small_to_tree_touching)
        start[[g, t, s]] = -np.log(3.0)
    else:
        a[g, t] = 0.0
        start[[g, t]] = -np.log(2.0)
    return a, start


def _unscanned(n_points: np.ndarray, cfg: SegmentationConfig) -> np.ndarray:
    """Slices in short runs without points (no scan line reached them), (T,) bool."""
    empty = np.asarray(n_points) == 0
    out = np.zeros(empty.shape, dtype=bool)
    if not empty.any() or cfg.max_unscanned_m <= 0:
        return out
    start, end, state = segments_from_states(empty.astype(np.int64))
    limit = cfg.max_unscanned_m / cfg.slice_width_m + 1e-9
    for a, b, e in zip(start, end, state, strict=True):
        if e and b - a <= limit:
            out[a:b] = True
    return out


def observation_log_likelihoods(features: SliceFeatures, cfg: SegmentationConfig) -> np.ndarray:
    """Per-slice observation log likelihoods.

    Parameters
    ----------
    features : SliceFeatures
        ``T`` slices.
    cfg : SegmentationConfig

    Returns
    -------
    (T, 4) float64
        Columns indexed by ``State``; floored at ``cfg.log_likelihood_floor``; 0 (no
        evidence) on unscanned slices (``cfg.max_unscanned_m``); the small-tree column of
        ``Model.WELLINGTON3`` is ``-inf`` (the state does not exist there).
    """
    out = np.empty((features.n_slices, 4))
    h = features.height
    out[:, State.GAP] = cfg.gap_height_m.log_pdf(h)
    if cfg.gap_clutter_fraction > 0:
        clutter = np.where(
            (h >= 0) & (h <= cfg.clutter_max_height_m),
            np.log(cfg.gap_clutter_fraction / cfg.clutter_max_height_m),
            -np.inf,
        )
        out[:, State.GAP] = np.logaddexp(
            np.log1p(-cfg.gap_clutter_fraction) + out[:, State.GAP], clutter
        )
    if cfg.model is Model.FOUR_STATE:
        out[:, State.TREE] = cfg.tree_volume_m3.log_pdf(features.volume)
        out[:, State.BOUNDARY] = cfg.boundary_dma_m3.log_pdf(features.dma)
        out[:, State.SMALL] = cfg.small_height_m.log_pdf(h)
    else:
        out[:, State.TREE] = cfg.tree_height_m.log_pdf(h)
        out[:, State.BOUNDARY] = cfg.boundary_height_m.log_pdf(h)
    np.maximum(out, cfg.log_likelihood_floor, out=out)
    out[_unscanned(features.n_points, cfg)] = 0.0
    if cfg.model is Model.WELLINGTON3:
        out[:, State.SMALL] = -np.inf
    return out


def trunk_positions(
    s: NDArray[np.float64],
    lateral: NDArray[np.float64],
    height: NDArray[np.float64],
    on_trunk: NDArray[np.bool_],
    line_offset_m: float,
    cfg: TreeConfig | None = None,
) -> NDArray[np.float64]:
    """Along-row positions (m) of the trunks seen in a pass, sorted.

    The hits of the trunk band (``cfg.trunk_band_m``) within ``cfg.trunk_lateral_m`` of the
    scanned line that lie on columns rising like a trunk (``on_trunk``,
    :func:`treeloc.rows.on_trunk_columns`), grouped along the row where they are no more than
    ``cfg.trunk_split_m`` apart; a group of at least ``cfg.trunk_min_hits`` hits is a trunk, at
    their mean position. These are the trunks the trees' own estimates pick from; here they are
    evidence for the segmentation (``SegmentationConfig.trunk_evidence``).
    """
    cfg = cfg or TreeConfig()
    s = np.asarray(s, dtype=np.float64)
    height = np.asarray(height, dtype=np.float64)
    keep = np.asarray(on_trunk, dtype=bool) & (height > cfg.trunk_band_m[0])
    keep &= height < cfg.trunk_band_m[1]
    keep &= np.abs(np.asarray(lateral, dtype=np.float64) - line_offset_m) < cfg.trunk_lateral_m
    hits = np.sort(s[keep])
    if hits.size == 0:
        return np.zeros(0)
    group = np.r_[0, np.cumsum(np.diff(hits) > cfg.trunk_split_m)]
    count = np.bincount(group)
    mean = np.bincount(group, weights=hits) / count
    return np.asarray(mean[count >= cfg.trunk_min_hits], dtype=np.float64)


#: Internal state of the decoding with trunk evidence and touching small trees: a small tree
#: next to a tree with no gap between them (reported as ``State.SMALL``).
_SMALL_TOUCHING = 4


def trunk_events(
    features: SliceFeatures,
    trunks_m: NDArray[np.float64],
    cfg: SegmentationConfig,
    touching: bool = False,
) -> Events:
    """The trunk term of the tree and small-tree segments (``SegmentationConfig.trunk_evidence``;
    ``touching``: also of the touching small trees' state, :func:`touching_small_model`)."""
    states: tuple[int, ...] = (int(State.TREE), int(State.SMALL))
    log_none: tuple[float, ...] = (cfg.trunk_none_log_weight, cfg.small_trunk_none_log_weight)
    if touching:
        states += (_SMALL_TOUCHING,)
        log_none += (cfg.touching_small_trunk_none_log_weight,)
    return Events(
        position=(np.asarray(trunks_m, dtype=np.float64) - features.s0_m) / features.slice_width_m,
        states=states,
        log_none=log_none,
        log_extra=cfg.trunk_extra_log_weight,
        centre_std=cfg.trunk_offset_std_m / cfg.slice_width_m,
        centre_floor=cfg.trunk_offset_floor_log_weight,
    )


def touching_small_model(
    log_obs: np.ndarray, log_dur: np.ndarray, cfg: SegmentationConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The four-state model with trunk evidence and a fifth state, the touching small tree.

    With trunk evidence a small tree that touches a tree (``p_tree_to_small_touching``,
    ``p_small_to_tree_touching``) is a state of its own, observed and lasting as a small tree,
    whose segment must show a trunk (``touching_small_trunk_none_log_weight``): a replant or a
    stunted tree under its neighbour's crown has a trunk of its own, the low skirt of a tree
    beside a gap has none. The small tree proper keeps the gap-only reading (gap -> small ->
    gap). Transitions: tree -> touching small with ``p_tree_to_small_touching`` (the tree's
    other exits share the rest); gap -> touching small with ``p_gap_to_small *
    p_small_to_tree_touching``, gap -> small with ``p_gap_to_small`` times the rest; touching
    small -> tree with ``p_small_to_tree_touching``, else -> gap.

    Returns
    -------
    log_obs (T, 5), log_trans (5, 5), log_dur (5, Dmax), log_start (5,)
    """
    g, t, s, st = int(State.GAP), int(State.TREE), int(State.SMALL), _SMALL_TOUCHING
    base = cfg.model_copy(update={"p_tree_to_small_touching": 0.0, "p_small_to_tree_touching": 0.0})
    a4, start4 = transition_log_probs(base)
    a = np.full((5, 5), -np.inf)
    a[:4, :4] = a4
    p_ts, p_st, p_gs = (
        cfg.p_tree_to_small_touching,
        cfg.p_small_to_tree_touching,
        cfg.p_gap_to_small,
    )
    with np.errstate(divide="ignore"):
        a[t, :4] += np.log1p(-p_ts)
        a[t, st] = np.log(p_ts)
        a[g, s] = np.log(p_gs) + np.log1p(-p_st)
        a[g, st] = np.log(p_gs) + np.log(p_st)
        a[st, t] = np.log(p_st)
        a[st, g] = np.log1p(-p_st)
    start = np.full(5, -np.log(4.0))
    start[:4] = np.where(np.isfinite(start4), -np.log(4.0), -np.inf)
    obs = np.concatenate([log_obs, log_obs[:, s : s + 1]], axis=1)
    dur = np.concatenate([log_dur, log_dur[s : s + 1]], axis=0)
    return obs, a, dur, start


def segment_row(
    features: SliceFeatures,
    cfg: SegmentationConfig | None = None,
    trunks_m: NDArray[np.float64] | None = None,
) -> Segmentation:
    """Segment one row side into gaps, trees, boundaries and small trees (paper 3.1).

    Parameters
    ----------
    features : SliceFeatures
        Slice features of the row side (``T`` slices).
    cfg : SegmentationConfig, optional
        Defaults to ``SegmentationConfig()``; its ``slice_width_m`` must match the features'.
    trunks_m : (E,) float64, optional
        Along-row positions (m) of the trunks seen in the pass (:func:`trunk_positions`):
        with ``cfg.trunk_evidence`` (four-state model) each tree segment expects one trunk
        near its middle. None: no trunk evidence (the paper's model).

    Returns
    -------
    Segmentation
        The Viterbi segmentation; ``trees()`` gives the tree and small-tree segments.
    """
    cfg = cfg or SegmentationConfig()
    if not np.isclose(features.slice_width_m, cfg.slice_width_m):
        raise ValueError(
            f"features have {features.slice_width_m} m slices, the config {cfg.slice_width_m} m"
        )
    log_obs = observation_log_likelihoods(features, cfg)
    log_trans, log_start = transition_log_probs(cfg)
    log_dur = duration_log_probs(cfg)
    events = None
    if trunks_m is not None and cfg.trunk_evidence and cfg.model is Model.FOUR_STATE:
        touching = cfg.p_tree_to_small_touching > 0 or cfg.p_small_to_tree_touching > 0
        events = trunk_events(features, trunks_m, cfg, touching)
        if touching:
            log_obs, log_trans, log_dur, log_start = touching_small_model(log_obs, log_dur, cfg)
    states, score = hsmm_viterbi(
        log_obs, log_trans, log_dur, log_start, censor_ends=cfg.censor_ends, events=events
    )
    states[states == _SMALL_TOUCHING] = State.SMALL
    start, end, state = segments_from_states(states)
    return Segmentation(states=states, start=start, end=end, state=state, log_score=score)


def _fit(values: np.ndarray, prior: Likelihood, min_std: float) -> Likelihood:
    if values.size < 2:
        return prior
    return prior.fitted(values, min_std)


def fit_likelihoods(
    features_list: Sequence[SliceFeatures],
    states_list: Sequence[np.ndarray],
    cfg: SegmentationConfig | None = None,
    min_std: float = 0.02,
) -> SegmentationConfig:
    """Fit the observation likelihoods from labelled slices (ours; the paper hand-tuned them).

    Each state's Gaussian gets the maximum-likelihood mean and standard deviation of its
    driving feature over the slices labelled with that state (for the model in ``cfg``:
    four-state: gap/small height, tree volume, boundary dma; Wellington: height for all).

    Parameters
    ----------
    features_list : sequence of SliceFeatures
        Slice features of labelled rows.
    states_list : sequence of (T_i,) int
        ``State`` per slice of each row (e.g. from :func:`truth_states`); negative entries are
        ignored.
    cfg : SegmentationConfig, optional
        Durations, transitions and model kept; defaults to ``SegmentationConfig()``.
    min_std : float
        Floor on fitted standard deviations (feature units).

    Returns
    -------
    SegmentationConfig
        A new config; a state with fewer than two labelled slices keeps its prior Gaussian.
    """
    cfg = cfg or SegmentationConfig()
    if len(features_list) != len(states_list):
        raise ValueError("features_list and states_list differ in length")
    feats: dict[str, list[np.ndarray]] = {"height": [], "volume": [], "dma": []}
    labels = []
    for f, st in zip(features_list, states_list, strict=True):
        st = np.asarray(st)
        if st.shape != (f.n_slices,):
            raise ValueError(f"states of shape {st.shape} for {f.n_slices} slices")
        feats["height"].append(f.height)
        feats["volume"].append(f.volume)
        feats["dma"].append(f.dma)
        labels.append(st)
    lab = np.concatenate(labels) if labels else np.zeros(0, dtype=np.int64)
    cat = {k: (np.concatenate(v) if v else np.zeros(0)) for k, v in feats.items()}

    def fit(state: State, feature: str, prior: Likelihood) -> Likelihood:
        return _fit(cat[feature][lab == state], prior, min_std)

    update = {"gap_height_m": fit(State.GAP, "height", cfg.gap_height_m)}
    if cfg.model is Model.FOUR_STATE:
        update["tree_volume_m3"] = fit(State.TREE, "volume", cfg.tree_volume_m3)
        update["boundary_dma_m3"] = fit(State.BOUNDARY, "dma", cfg.boundary_dma_m3)
        update["small_height_m"] = fit(State.SMALL, "height", cfg.small_height_m)
    else:
        update["tree_height_m"] = fit(State.TREE, "height", cfg.tree_height_m)
        update["boundary_height_m"] = fit(State.BOUNDARY, "height", cfg.boundary_height_m)
    return cfg.model_copy(update=update)
