"""The orchard HSMM: brute force and hand-scored paths on the model's own tables, trees
recovered from synthetic rows and from the simulator, truth labelling, fitting.

Timings are in ``benchmarks/bench_segment.py``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from pydantic import ValidationError
from scipy.special import logsumexp

from treeloc.experiments.truth import contiguous_labels, slice_majority_label, truth_states
from treeloc.hsmm import segments_from_states
from treeloc.segment import (
    Model,
    SegmentationConfig,
    State,
    duration_log_probs,
    fit_likelihoods,
    observation_log_likelihoods,
    segment_row,
    transition_log_probs,
)
from treeloc.slices import SliceConfig, SliceFeatures, compute_slices, moving_average

W = 0.2


@dataclass(frozen=True)
class SyntheticRow:
    features: SliceFeatures
    tree_id: np.ndarray  # (T,) truth tree id per slice, -1 gap
    small_ids: set[int]


def synthetic_row(
    seed: int,
    length_m: float = 120.0,
    p_missing: float = 0.08,
    p_small: float = 0.08,
    cfg: SliceConfig | None = None,
) -> SyntheticRow:
    """Slice features of a synthetic orchard row.

    Trees are ellipsoidal crowns, 3.5-6.5 m wide, 3.5-7.5 m tall, planted so that crowns
    usually touch or overlap slightly; the slice height is the crown top, the volume grows with
    the crown's vertical span at that slice (so it dips where crowns meet), plus noise. Missing
    trees leave gaps with weeds (0-0.4 m); small replants are 1-2 m wide, 1-2.5 m tall.
    """
    cfg = cfg or SliceConfig()
    rng = np.random.default_rng(seed)
    n_slices = int(round(length_m / W))
    x = (np.arange(n_slices) + 0.5) * W
    height = rng.uniform(0.0, 0.4, n_slices)
    volume = rng.uniform(0.0, 0.02, n_slices)
    best_span = np.zeros(n_slices)
    tree_id = np.full(n_slices, -1)
    small_ids: set[int] = set()
    pos = rng.uniform(-2.0, 2.0)
    k = 0
    while pos < length_m + 4:
        width = float(np.clip(rng.normal(5.0, 0.6), 3.5, 6.5))
        u = rng.random()
        if u < p_missing:
            pos += width
            continue
        if u < p_missing + p_small:
            w_small = rng.uniform(1.0, 2.0)
            c = pos + width / 2
            half, top, base = w_small / 2, rng.uniform(1.0, 2.5), 0.3
            small_ids.add(k)
        else:
            c = pos + width / 2
            half, top = width / 2 + rng.uniform(0.0, 0.3), rng.uniform(3.5, 7.5)
            base = rng.uniform(0.6, 1.2)
        r = np.clip(1 - ((x - c) / half) ** 2, 0, None)
        prof = np.sqrt(r)
        span = (top - base) * prof
        crown_top = base + (top - base) * (0.5 + 0.5 * prof)
        inside = r > 0
        take = inside & (span > best_span)
        tree_id[take] = k
        best_span[take] = span[take]
        height[inside] = np.maximum(height[inside], crown_top[inside])
        vol = 0.11 * span * rng.uniform(0.8, 1.2)
        volume[inside] = np.maximum(volume[inside], vol[inside])
        k += 1
        pos += width + rng.normal(0.0, 0.15)
    has = tree_id >= 0
    height[has] += rng.normal(0.0, 0.25, has.sum())
    volume[has] = np.clip(volume[has] * rng.normal(1.0, 0.12, has.sum()), 0.0, None)
    height = np.clip(height, 0.0, None)
    dma = moving_average(volume, cfg.dma_broad_m, W) - moving_average(volume, cfg.dma_narrow_m, W)
    feats = SliceFeatures(
        s0_m=0.0,
        slice_width_m=W,
        height=height,
        volume=volume,
        dma=dma,
        n_points=np.full(n_slices, 100, dtype=np.int64),
    )
    return SyntheticRow(feats, tree_id, small_ids)


def _truth_trees(row: SyntheticRow):
    st = truth_states(row.tree_id, row.small_ids)
    start, end, state = segments_from_states(st)
    keep = (state == State.TREE) | (state == State.SMALL)
    return start[keep], end[keep], state[keep] == State.SMALL


def _match(true_start, true_end, pred_start, pred_end, tol):
    """Pairs trees whose start and end both lie within ``tol`` slices; returns #matched."""
    used = np.zeros(len(pred_start), dtype=bool)
    n = 0
    for a, b in zip(true_start, true_end, strict=True):
        ok = (np.abs(pred_start - a) <= tol) & (np.abs(pred_end - b) <= tol) & ~used
        if ok.any():
            used[np.flatnonzero(ok)[0]] = True
            n += 1
    return n


@pytest.mark.parametrize("seed", range(8))
def test_recovers_synthetic_trees(seed):
    row = synthetic_row(seed)
    seg = segment_row(row.features, SegmentationConfig())
    ps, pe, psmall = seg.trees()
    ts, te, tsmall = _truth_trees(row)
    # Trees cut by the row ends are partial: compare interior trees only.
    interior = (ts > 0) & (te < row.features.n_slices)
    n_ok = _match(ts[interior], te[interior], ps, pe, tol=2)
    print(
        f"seed={seed} true={len(ts)} pred={len(ps)} interior={interior.sum()} matched={n_ok}"
        f" small true={tsmall.sum()} pred={psmall.sum()}"
    )
    # A sliver of a tree cut by a row end may be missed or found: count within one.
    assert abs(len(ps) - len(ts)) <= 1
    assert n_ok >= 0.85 * interior.sum()


def test_small_trees_labelled_small():
    n_true = n_ok = n_pred = 0
    for seed in range(6):
        row = synthetic_row(100 + seed, p_small=0.25, p_missing=0.05)
        ps, pe, psmall = segment_row(row.features).trees()
        ts, te, tsmall = _truth_trees(row)
        ok = _match(ts[tsmall], te[tsmall], ps[psmall], pe[psmall], tol=2)
        print(f"seed={100 + seed} small true={tsmall.sum()} matched={ok} pred={psmall.sum()}")
        n_true, n_ok, n_pred = n_true + tsmall.sum(), n_ok + ok, n_pred + psmall.sum()
    assert n_ok >= 0.75 * n_true
    assert n_pred <= n_true


def test_wellington_baseline_runs_and_finds_trees():
    row = synthetic_row(3, p_small=0.0)
    cfg = SegmentationConfig(model=Model.WELLINGTON3)
    seg = segment_row(row.features, cfg)
    assert not np.any(seg.states == State.SMALL)
    ps, _, psmall = seg.trees()
    ts, _, _ = _truth_trees(row)
    print(f"wellington: true={len(ts)} pred={len(ps)}")
    assert not psmall.any()
    assert abs(len(ps) - len(ts)) <= 0.3 * len(ts)


def test_fit_likelihoods_recovers_and_improves():
    rows = [synthetic_row(200 + i) for i in range(6)]
    states = [truth_states(r.tree_id, r.small_ids) for r in rows]
    # A badly scaled prior (volumes as if from a sparser scanner): fitting must repair it.
    bad = SegmentationConfig().model_copy(
        update={
            "tree_volume_m3": SegmentationConfig().tree_volume_m3.model_copy(
                update={"mean": 1.5, "std": 0.2}
            )
        }
    )
    fitted = fit_likelihoods([r.features for r in rows], states, bad)
    assert fitted.tree_volume_m3.mean == pytest.approx(
        np.concatenate(
            [r.features.volume[s == State.TREE] for r, s in zip(rows, states, strict=True)]
        ).mean()
    )
    assert fitted.tree_width_mean_m == bad.tree_width_mean_m
    assert fitted.boundary_dma_m3.mean > 0
    test = synthetic_row(300)
    ts, te, _ = _truth_trees(test)
    scores = {}
    for name, c in (("bad", bad), ("fitted", fitted)):
        ps, pe, _ = segment_row(test.features, c).trees()
        scores[name] = _match(ts, te, ps, pe, tol=2)
    print(f"matched trees of {len(ts)}: {scores}")
    assert scores["fitted"] >= scores["bad"]
    assert scores["fitted"] >= 0.85 * len(ts)
    w3 = fit_likelihoods(
        [r.features for r in rows], states, SegmentationConfig(model=Model.WELLINGTON3)
    )
    assert w3.tree_height_m.mean > 3.0
    assert w3.tree_volume_m3 == SegmentationConfig().tree_volume_m3


def test_truth_states():
    ids = np.array([-1, -1, 3, 3, 3, 4, 4, -1, 7, 7, 8, -1])
    st = truth_states(ids, {7})
    g, t, b, s = State.GAP, State.TREE, State.BOUNDARY, State.SMALL
    np.testing.assert_array_equal(st, [g, g, t, t, t, b, t, g, s, s, b, g])
    np.testing.assert_array_equal(truth_states(np.array([2, 2]), set()), [t, t])
    assert truth_states(np.zeros(0, dtype=int), set()).shape == (0,)


def test_contiguous_labels():
    ids = np.array([-1, 3, 3, 3, 4, 3, 4, 4, 4, -1, 4, 4, -1, 9, -1, 5, 5, 5, 5])
    # 3 spans 1-5, 4 spans 4-11: overlap [4, 6) cut at 5; the hole at 9 is filled; the
    # one-slice fragment 9 is dropped.
    np.testing.assert_array_equal(
        contiguous_labels(ids), [-1, 3, 3, 3, 3, 4, 4, 4, 4, 4, 4, 4, -1, -1, -1, 5, 5, 5, 5]
    )
    np.testing.assert_array_equal(contiguous_labels(np.full(4, -1)), np.full(4, -1))
    np.testing.assert_array_equal(
        contiguous_labels(np.array([1, 2, 1, 2]), min_slices=1), [1, 1, 2, 2]
    )


def test_slice_majority_label():
    f = compute_slices(np.array([0.0, 1.0]), np.zeros(2), np.ones(2), s_range=(0.0, 1.0))
    s = np.array([0.05, 0.1, 0.15, 0.3, 0.35, 0.5, 0.55, 0.9, 1.5, -0.1])
    lab = np.array([1, 1, 2, -1, -1, 5, 4, 2, 9, 9])
    # slice 0: {1,1,2} -> 1; slice 1: only unlabelled -> -1; slice 2: tie 4/5 -> 4;
    # slice 3: none -> -1; slice 4: 2; out-of-range points ignored.
    np.testing.assert_array_equal(slice_majority_label(s, lab, f), [1, -1, 4, -1, 2])


_TOUCHING = {"p_tree_to_small_touching": 0.002, "p_small_to_tree_touching": 0.3}
_GAP_ONLY = {"p_tree_to_small_touching": 0.0, "p_small_to_tree_touching": 0.0}


def test_model_structure():
    cfg = SegmentationConfig(**_TOUCHING)
    a, start = transition_log_probs(cfg)
    g, t, b, s = State.GAP, State.TREE, State.BOUNDARY, State.SMALL
    allowed = {(g, g), (g, t), (g, s), (t, b), (t, g), (b, t), (s, g), (t, s), (s, t)}
    for i in State:
        for j in State:
            assert np.isfinite(a[i, j]) == ((i, j) in allowed)
    assert np.isneginf(start[b])
    dur = duration_log_probs(cfg)
    assert np.all(np.isneginf(dur[b, 1:])) and dur[b, 0] == 0.0
    np.testing.assert_allclose(np.logaddexp.reduce(dur, axis=1), 0.0, atol=1e-12)
    assert np.all(np.isneginf(dur[g, : cfg.slices(cfg.gap_min_m) - 1]))
    assert np.argmax(dur[t]) + 1 == cfg.slices(cfg.tree_width_mean_m)
    w3 = SegmentationConfig(model=Model.WELLINGTON3)
    a3, start3 = transition_log_probs(w3)
    assert np.all(np.isneginf(a3[:, s])) and np.isneginf(start3[s])
    np.testing.assert_allclose(np.logaddexp.reduce(a3[t]), 0.0, atol=1e-12)
    for i in (g, t, s):  # every exit distribution sums to one (gap: besides gap -> gap)
        row = a[i].copy()
        row[g] = -np.inf if i == g else row[g]
        np.testing.assert_allclose(np.logaddexp.reduce(row), 0.0, atol=1e-12)
    a0, _ = transition_log_probs(SegmentationConfig(**_GAP_ONLY))
    assert np.isneginf(a0[t, s]) and np.isneginf(a0[s, t]) and a0[s, g] == 0.0
    with pytest.raises(ValidationError):
        SegmentationConfig(gap_min_m=3.0, gap_max_m=2.0)


def test_long_gap_feasible_and_empty_ends():
    # 80 m of nothing (longer than gap_max_m) between two trees.
    row = synthetic_row(5, length_m=30.0)
    n = row.features.n_slices
    pad = 400
    f = row.features

    def cat(x, fill):
        return np.concatenate([x, np.full(pad, fill), x])

    feats = SliceFeatures(
        0.0, W, cat(f.height, 0.1), cat(f.volume, 0.0), cat(f.dma, 0.0), cat(f.n_points, 0)
    )
    # A long run without points is emptiness (not "unscanned"): gap.
    seg = segment_row(feats)
    assert np.all(seg.states[n + 10 : n + pad - 10] == State.GAP)


def test_unscanned_slices_carry_no_evidence():
    # Every third slice unscanned (sparse scan lines): the tree count must not change.
    row = synthetic_row(2)
    f = row.features
    holes = np.zeros(f.n_slices, dtype=bool)
    holes[::3] = True
    n_pts = np.where(holes, 0, f.n_points)
    vol = np.where(holes, 0.0, f.volume)
    from treeloc.slices import difference_of_moving_averages

    sparse = SliceFeatures(
        0.0,
        W,
        np.where(holes, 0.0, f.height),
        vol,
        difference_of_moving_averages(vol, n_pts > 0, SliceConfig()),
        n_pts,
    )
    ref = segment_row(f).trees()
    got = segment_row(sparse).trees()
    ts, te, _ = _truth_trees(row)
    print(f"trees: truth {len(ts)}, full {len(ref[0])}, sparse {len(got[0])}")
    assert abs(len(got[0]) - len(ts)) <= 1
    assert _match(ts, te, got[0], got[1], tol=2) >= 0.8 * len(ts)
    off = segment_row(sparse, SegmentationConfig(max_unscanned_m=0.0)).trees()
    print(f"read as empty: {len(off[0])} trees")
    # Read as empty, holes cut trees apart or merge them: the count moves off the truth.
    assert abs(len(off[0]) - len(ts)) > abs(len(got[0]) - len(ts))


def _tables(cfg, features):
    """The model's tables: start, transition, duration and observation log probabilities."""
    log_trans, log_start = transition_log_probs(cfg)
    return log_start, log_trans, duration_log_probs(cfg), observation_log_likelihoods(features, cfg)


def _hand_score(segs, tables, censor_ends=True):
    """Joint log score of a segmentation ``[(state, duration), ...]`` computed directly from
    the model's tables (paper 3.1): start, transitions, durations (log survival for the
    end-censored first and last segment) and per-slice observations. Independent of the
    kernel and of :func:`treeloc.hsmm.path_log_score`."""
    log_start, log_trans, log_dur, log_obs = tables
    d_max = log_dur.shape[1]
    score, t = 0.0, 0
    for k, (s, d) in enumerate(segs):
        if d > d_max:
            return -np.inf
        score += log_start[s] if k == 0 else log_trans[segs[k - 1][0], s]
        if censor_ends and k in (0, len(segs) - 1):
            score += logsumexp(log_dur[s, d - 1 :])
        else:
            score += log_dur[s, d - 1]
        for u in range(t, t + d):
            score += log_obs[u, s]
        t += d
    assert t == log_obs.shape[0]
    return float(score)


def _decoded_segments(seg):
    return [(int(s), int(b - a)) for a, b, s in zip(seg.start, seg.end, seg.state, strict=True)]


def test_path_score_by_hand_and_locally_optimal():
    row = synthetic_row(11)
    cfg = SegmentationConfig()
    seg = segment_row(row.features, cfg)
    segs = _decoded_segments(seg)
    # No gap run is longer than gap_max_m here, so no gap -> gap split was used and the
    # run-length segments are the decoded segments.
    assert max(d for s, d in segs if s == State.GAP) <= cfg.slices(cfg.gap_max_m)
    assert len(segs) > 20
    tables = _tables(cfg, row.features)
    score = _hand_score(segs, tables)
    assert seg.log_score == pytest.approx(score, abs=1e-6)
    # Moving any boundary between two segments by one slice does not raise the score.
    for k in range(len(segs) - 1):
        for shift in (-1, 1):
            alt = list(segs)
            alt[k] = (segs[k][0], segs[k][1] + shift)
            alt[k + 1] = (segs[k + 1][0], segs[k + 1][1] - shift)
            if min(alt[k][1], alt[k + 1][1]) >= 1:
                assert _hand_score(alt, tables) <= score + 1e-9


# A model of short trees for brute force: durations of a few slices, so that every
# segmentation of a short sequence can be enumerated.
_TINY = {
    "tree_width_mean_m": 0.8,
    "tree_width_std_m": 0.3,
    "max_tree_width_m": 1.0,
    "small_width_min_m": 0.4,
    "small_width_max_m": 0.8,
    "gap_min_m": 0.4,
    "gap_max_m": 1.0,
}


def _tiny_features(rng, n_slices):
    """Random slice features of a short row: pieces of gap, tree and small tree, each with
    the feature values of its kind plus noise; a few unscanned slices."""
    height = np.empty(n_slices)
    volume = np.empty(n_slices)
    t = 0
    while t < n_slices:
        kind = rng.choice(["gap", "tree", "small"], p=[0.4, 0.45, 0.15])
        d = int(rng.integers(2, 5))
        sl = slice(t, min(t + d, n_slices))
        n = sl.stop - sl.start
        if kind == "gap":
            height[sl] = rng.uniform(0.0, 0.4, n)
            volume[sl] = rng.uniform(0.0, 0.02, n)
        elif kind == "tree":
            height[sl] = rng.uniform(3.0, 7.0, n)
            volume[sl] = rng.uniform(0.2, 0.9, n)
        else:
            height[sl] = rng.uniform(1.0, 2.5, n)
            volume[sl] = rng.uniform(0.02, 0.1, n)
        t += d
    n_points = np.where(rng.random(n_slices) < 0.1, 0, 50)
    dma = (moving_average(volume, 1.2, W) - moving_average(volume, 0.6, W)) + rng.normal(
        0.0, 0.05, n_slices
    )
    return SliceFeatures(0.0, W, height, volume, dma, n_points.astype(np.int64))


def _brute_force_segmentation(features, cfg):
    """Best segmentation by enumerating every (state, duration) sequence that the model's
    transitions and durations allow, scored term by term as in :func:`_hand_score` (in plain
    Python floats, accumulated along the enumeration)."""
    tables = _tables(cfg, features)
    log_start, log_trans, log_dur, log_obs = (np.asarray(x).tolist() for x in tables)
    log_surv = [[float(logsumexp(row[d:])) for d in range(len(row))] for row in log_dur]
    n_t, d_max, n_states = len(log_obs), len(log_dur[0]), len(log_dur)
    neg_inf = float("-inf")
    best = [neg_inf, None]

    def extend(segs, t, score):
        if t == n_t:
            if score > best[0]:
                best[0], best[1] = score, list(segs)
            return
        prev = segs[-1][0] if segs else None
        for s in range(n_states):
            enter = log_start[s] if prev is None else log_trans[prev][s]
            if enter == neg_inf:
                continue
            obs = 0.0
            for d in range(1, min(d_max, n_t - t) + 1):
                obs += log_obs[t + d - 1][s]
                censored = cfg.censor_ends and (t == 0 or t + d == n_t)
                dur = log_surv[s][d - 1] if censored else log_dur[s][d - 1]
                if dur == neg_inf or obs == neg_inf:
                    continue
                segs.append((s, d))
                extend(segs, t + d, score + enter + dur + obs)
                segs.pop()

    extend([], 0, 0.0)
    if best[1] is not None:
        assert _hand_score(best[1], tables, cfg.censor_ends) == pytest.approx(best[0], abs=1e-9)
    return best[0], best[1]


@pytest.mark.parametrize("touching", [False, True])
@pytest.mark.parametrize("model", [Model.FOUR_STATE, Model.WELLINGTON3])
@pytest.mark.parametrize("seed", range(6))
def test_segment_row_against_brute_force(seed, model, touching):
    rng = np.random.default_rng(seed)
    features = _tiny_features(rng, int(rng.integers(9, 12)))
    extra = {"p_tree_to_small_touching": 0.05, "p_small_to_tree_touching": 0.3} if touching else {}
    cfg = SegmentationConfig(model=model, **_TINY, **extra)
    ref_score, ref_segs = _brute_force_segmentation(features, cfg)
    assert np.isfinite(ref_score)
    seg = segment_row(features, cfg)
    print(
        f"seed={seed} {model.value} T={features.n_slices} score={seg.log_score} "
        f"brute force={ref_score} segments={ref_segs}"
    )
    assert seg.log_score == pytest.approx(ref_score, abs=1e-9)
    np.testing.assert_array_equal(seg.states, np.repeat(*np.array(ref_segs).T))


def _touching_small_features(small_slices, tree_slices, rng):
    """A tree, a small tree and a tree with no gap slice between them: the small tree's
    slices are 1.5-2 m high with little volume, the trees' 4-6 m with full volume."""
    kinds = ["tree"] * tree_slices + ["small"] * small_slices + ["tree"] * tree_slices
    tree = np.array([k == "tree" for k in kinds])
    n = tree.size
    height = np.where(tree, rng.uniform(4.0, 6.0, n), rng.uniform(1.5, 2.0, n))
    volume = np.where(tree, rng.uniform(0.4, 0.8, n), rng.uniform(0.03, 0.08, n))
    dma = moving_average(volume, 1.2, W) - moving_average(volume, 0.6, W)
    return SliceFeatures(0.0, W, height, volume, dma, np.full(n, 50, dtype=np.int64)), kinds


@pytest.mark.parametrize("seed", range(3))
def test_small_tree_between_touching_crowns_brute_force(seed):
    """A small tree between two touching crowns (no gap) is decoded as a small tree, and the
    decoded path is the best of every segmentation the model allows (enumerated)."""
    rng = np.random.default_rng(50 + seed)
    features, kinds = _touching_small_features(3, 4, rng)
    # Tiny trees (<= 5 slices) hold little evidence against a prior: a likelier touching exit.
    cfg = SegmentationConfig(**_TINY, p_tree_to_small_touching=0.05, p_small_to_tree_touching=0.3)
    ref_score, ref_segs = _brute_force_segmentation(features, cfg)
    seg = segment_row(features, cfg)
    assert seg.log_score == pytest.approx(ref_score, abs=1e-9)
    np.testing.assert_array_equal(seg.states, np.repeat(*np.array(ref_segs).T))
    assert [s for s, _ in ref_segs] == [State.TREE, State.SMALL, State.TREE]
    # The gap-only reading (small only after a gap) cannot find it.
    gap_only = cfg.model_copy(
        update={"p_tree_to_small_touching": 0.0, "p_small_to_tree_touching": 0.0}
    )
    _, small_seg = _brute_force_segmentation(features, gap_only)
    assert State.SMALL not in {s for s, _ in small_seg}
    assert not segment_row(features, gap_only).trees()[2].any()


@pytest.mark.parametrize("seed", range(3))
def test_small_tree_between_touching_crowns_full_size(seed):
    """Full-size widths, the suggested touching probabilities: tree (5 m), replant (1.6 m),
    tree (5 m), touching; the default gap-only reading cannot find it."""
    rng = np.random.default_rng(70 + seed)
    features, kinds = _touching_small_features(8, 25, rng)
    start, end, small = segment_row(features, SegmentationConfig(**_TOUCHING)).trees()
    assert small.tolist() == [False, True, False]
    assert abs(start[1] - 25) <= 1 and abs(end[1] - 33) <= 1
    assert not segment_row(features, SegmentationConfig(**_GAP_ONLY)).trees()[2].any()


# --- on the simulator (treeloc.simulate), through the pipeline's stage 1-2 ---------------------


def _simulated_passes(orchard_seed: int):
    from treeloc.config import TreelocConfig
    from treeloc.pipeline import process_pass
    from treeloc.rows import find_row_passes, pass_points
    from treeloc.simulate import simulate

    # 20 Hz as the full simulation (the small default of 6 Hz leaves scan lines 0.25 m apart).
    sim = simulate(small=True, orchard_seed=orchard_seed, seed=0, rate_hz=20.0)
    cfg = TreelocConfig()
    rows = find_row_passes(sim.survey.trajectory, cfg.rows)
    in_pass = pass_points(sim.survey.gps_time, rows)
    trees = sim.truth.trees
    small_ids = set(np.asarray(trees["tree_id"])[np.asarray(trees["kind"]) == "small"].tolist())
    out = []
    for i, row in enumerate(rows):
        idx = np.flatnonzero(in_pass == i)
        if idx.size == 0:
            continue
        p = process_pass(sim.survey, row, idx, cfg)
        tid = slice_majority_label(p.point_s, sim.truth.point_tree_id[p.point_index], p.features)
        out.append((p.features, truth_states(contiguous_labels(tid), small_ids)))
    return out


def _score(passes, cfg):
    n_ok = n_true = 0
    for f, st in passes:
        a, b, s = segments_from_states(st)
        keep = (s == State.TREE) | (s == State.SMALL)
        ts, te = a[keep], b[keep]
        ps, pe, _ = segment_row(f, cfg).trees()
        interior = (ts > 0) & (te < f.n_slices)
        n_ok += _match(ts[interior], te[interior], ps, pe, tol=2)
        n_true += interior.sum()
        assert abs(len(ps) - len(ts)) <= 2
    return n_ok / n_true, n_true


def test_on_simulator():
    train, test = _simulated_passes(0), _simulated_passes(1)
    default = SegmentationConfig()
    fitted = fit_likelihoods([f for f, _ in train], [st for _, st in train], default)
    rate_default, n = _score(test, default)
    rate_fitted, _ = _score(test, fitted)
    rate_w3, _ = _score(test, SegmentationConfig(model=Model.WELLINGTON3))
    print(
        f"simulator: {n} interior trees; within 2 slices: default {rate_default:.3f}, "
        f"fitted {rate_fitted:.3f}, wellington3 {rate_w3:.3f}"
    )
    assert rate_default >= 0.85
    assert rate_fitted >= 0.8
    # The height-only three-state baseline finds most trees, but no more than the paper's
    # four-state model.
    assert 0.7 <= rate_w3 <= rate_default


_PAPER = {"trunk_evidence": False, **_GAP_ONLY}


def _crowded_counts(orchard_seed: int, configs):
    """Table 1 counts and (small trees found, small trees) of a small simulated crowded
    orchard (nearly all crowns touching, ~8% small trees) at the full simulation's 20 Hz, each
    pass segmented as the pipeline does (its slice features and trunks), per config."""
    from treeloc.experiments.segmentation_eval import SegmentationCounts, evaluate_pass, slice_truth
    from treeloc.pipeline import map_survey
    from treeloc.simulate import simulate

    sim = simulate("crowded", orchard_seed=orchard_seed, seed=0, small=True, rate_hz=20.0)
    res = map_survey(sim.survey)
    labels = np.asarray(sim.truth.point_tree_id)
    kinds = np.asarray(sim.truth.trees["kind"])
    small_ids = set(np.asarray(sim.truth.trees["tree_id"])[kinds == "small"].tolist())
    out = []
    for cfg in configs:
        total = SegmentationCounts()
        n_small = n_small_found = 0
        for p in res.passes:
            truth = contiguous_labels(
                slice_truth(p.point_slice, labels[p.point_index], p.features.n_slices)
            )
            start, end, small = segment_row(p.features, cfg, p.trunks_m).trees()
            total += evaluate_pass(truth, start, end)
            for t in set(truth[truth >= 0].tolist()) & small_ids:
                idx = np.flatnonzero(truth == t)
                if idx.size < 3:
                    continue
                n_small += 1
                n_small_found += bool(np.any(small & (start <= idx[-1]) & (end > idx[0])))
        print(
            f"orchard {orchard_seed}: trees={total.truth_trees} TP={total.true_positives} "
            f"FP={total.false_positives} merges={total.merges} small {n_small_found}/{n_small}"
        )
        out.append((total, n_small_found, n_small))
    return out


def test_crowded_small_orchard_finds_small_trees():
    """Crowded orchard 0: every small tree is found as a small tree, no false tree, at most
    one tree of 55 missed, by the defaults and by the paper's model (no trunk evidence, small
    trees after gaps only)."""
    for total, n_small_found, n_small in _crowded_counts(
        0, (SegmentationConfig(), SegmentationConfig(**_PAPER))
    ):
        assert n_small >= 3 and n_small_found == n_small
        assert total.false_positives == 0
        assert total.true_positives >= total.truth_trees - 1


def test_crowded_small_orchard_trunks_part_merged_crowns():
    """Crowded orchard 4: two grown trees whose crowns overlap with no volume dip between them
    are one segment for the paper's model; the trunks seen (trunk evidence, the default) part
    them: every tree found, no false tree added, every small tree found."""
    (default, small_found, n_small), (paper, _, _) = _crowded_counts(
        4, (SegmentationConfig(), SegmentationConfig(**_PAPER))
    )
    assert default.true_positives == default.truth_trees and default.merges == 0
    assert default.false_positives <= paper.false_positives
    assert small_found == n_small
    assert paper.merges >= 1  # the case this test is about (simulator orchard 4)
