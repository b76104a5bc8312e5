"""The map HMM on synthetic maps with noisy copies as observations (paper 3.3, 4.4)."""

from __future__ import annotations

import numpy as np
import pytest

from treeloc.hmm import forward
from treeloc.likelihood import NoiseModel, default_match_likelihood, noisy_copy, typical_profiles
from treeloc.localise import (
    DirectionModel,
    LocaliserConfig,
    MapModel,
    OnlineLocaliser,
    localise_offline,
    localise_online,
)
from treeloc.signatures import Signatures

LIK = default_match_likelihood()


def synthetic(seed, n_rows=10, route_rows=(3, 7, 1, 8), height_noise_m=0.25, boundary=1.0):
    """Map of rows of 20-50 trees (noisy scan 1) and a route over some rows (noisy scan 2)."""
    rng = np.random.default_rng(seed)
    lens = rng.integers(20, 51, size=n_rows)
    row_starts = np.concatenate([[0], np.cumsum(lens)[:-1]])
    prof = typical_profiles(int(lens.sum()), rng)
    mp = Signatures.from_list([noisy_copy(p, rng, height_noise_m, boundary) for p in prof])
    route = np.concatenate([np.arange(row_starts[r], row_starts[r] + lens[r]) for r in route_rows])
    obs = Signatures.from_list([noisy_copy(prof[i], rng, height_noise_m, boundary) for i in route])
    return mp, row_starts, lens, prof, route, obs, rng


def _tp(m):
    """(tree, probability) of a Matches."""
    return m.tree, m.probability


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_offline_directed_high(seed):
    mp, row_starts, _, _, route, obs, _ = synthetic(seed)
    best, prob = _tp(localise_offline(mp, row_starts, obs, LIK, LocaliserConfig()))
    ratio = np.mean(best == route)
    print(f"seed={seed} offline directed correct={ratio:.4f}")
    assert ratio >= 0.98
    assert np.all((prob > 0) & (prob <= 1 + 1e-12))


@pytest.mark.parametrize("seed", [0, 1])
def test_online_directed_after_convergence(seed):
    mp, row_starts, _, _, route, obs, _ = synthetic(seed)
    best, prob = _tp(localise_online(mp, row_starts, obs, LIK, LocaliserConfig()))
    late = np.mean(best[10:] == route[10:])
    print(f"seed={seed} online directed all={np.mean(best == route):.4f} after 10={late:.4f}")
    assert late >= 0.95


def test_undirected_not_better_than_directed_on_average():
    # harder noise so the two models differ; average over seeds
    d_r, u_r = [], []
    for seed in range(4):
        mp, row_starts, _, _, route, obs, _ = synthetic(seed, height_noise_m=0.6, boundary=2.0)
        for model, acc in ((DirectionModel.DIRECTED, d_r), (DirectionModel.UNDIRECTED, u_r)):
            best, _ = _tp(
                localise_online(mp, row_starts, obs, LIK, LocaliserConfig(direction=model))
            )
            acc.append(np.mean(best == route))
    print(f"online directed={np.mean(d_r):.4f} undirected={np.mean(u_r):.4f}")
    assert np.mean(u_r) <= np.mean(d_r)


def test_reversed_pass_mirrored_beats_undirected():
    mp, row_starts, lens, prof, _, _, rng = synthetic(4)
    r = 5
    rev = np.arange(row_starts[r], row_starts[r] + lens[r])[::-1]
    # reversing: trees come in reverse order, each seen mirrored
    obs = Signatures.from_list([noisy_copy(prof[i], rng)[::-1] for i in rev])
    ratios = {}
    for model in (DirectionModel.UNDIRECTED, DirectionModel.MIRRORED):
        best, _ = _tp(localise_offline(mp, row_starts, obs, LIK, LocaliserConfig(direction=model)))
        ratios[model] = np.mean(best == rev)
    known, _ = _tp(
        localise_offline(
            mp, row_starts, obs, LIK, LocaliserConfig(direction="mirrored"), gear=-np.ones(len(rev))
        )
    )
    print(f"reversed pass: {ratios}, mirrored+gear={np.mean(known == rev):.3f}")
    assert ratios[DirectionModel.MIRRORED] >= 0.95
    assert ratios[DirectionModel.MIRRORED] > ratios[DirectionModel.UNDIRECTED]
    assert np.mean(known == rev) >= 0.95
    best_states = localise_offline(
        mp, row_starts, obs, LIK, LocaliserConfig(direction="mirrored")
    ).state
    assert np.mean(best_states >= len(mp)) > 0.9  # reverse states chosen


def test_mixed_forward_and_reverse_with_gear():
    mp, row_starts, lens, prof, _, _, rng = synthetic(5)
    fwd = np.arange(row_starts[2], row_starts[2] + lens[2])
    rev = np.arange(row_starts[6], row_starts[6] + lens[6])[::-1]
    route = np.concatenate([fwd, rev])
    sigs = [noisy_copy(prof[i], rng) for i in fwd] + [noisy_copy(prof[i], rng)[::-1] for i in rev]
    gear = np.concatenate([np.ones(fwd.size), -np.ones(rev.size)]).astype(int)
    cfg = LocaliserConfig(direction=DirectionModel.MIRRORED)
    best, _ = _tp(localise_offline(mp, row_starts, Signatures.from_list(sigs), LIK, cfg, gear=gear))
    assert np.mean(best == route) >= 0.95
    loc = OnlineLocaliser(mp, row_starts, LIK, cfg)
    for s, g in zip(sigs, gear, strict=True):
        res = loc.step(s, int(g))
        half = res.posterior[len(mp) :] if g == 1 else res.posterior[: len(mp)]
        assert half.sum() == 0.0  # the disallowed direction has no mass
        assert res.reversed == (g == -1)


def test_online_equals_forward_kernel_exact():
    mp, row_starts, _, _, route, obs, _ = synthetic(6)
    cfg = LocaliserConfig(direction=DirectionModel.UNDIRECTED, prune_mass=0.0)
    model = MapModel(mp, row_starts, LIK, cfg)
    lik = np.stack([model.emission(obs[t]) for t in range(len(obs))])
    alpha, _ = forward(model.start, lik, model.transition)
    loc = OnlineLocaliser(mp, row_starts, LIK, cfg)
    for t in range(len(obs)):
        res = loc.step(obs[t])
        np.testing.assert_allclose(res.posterior, alpha[t], atol=1e-13)
        assert res.best_tree == int(np.argmax(alpha[t]))


@pytest.mark.parametrize("direction", list(DirectionModel))
def test_pruning_error_within_bound(direction):
    mp, row_starts, _, _, route, obs, _ = synthetic(7)
    exact = OnlineLocaliser(
        mp, row_starts, LIK, LocaliserConfig(direction=direction, prune_mass=0.0)
    )
    prune_mass = 1e-8
    cfg = LocaliserConfig(direction=direction, prune_mass=prune_mass)
    pruned = OnlineLocaliser(mp, row_starts, LIK, cfg)
    supports = []
    for t in range(len(obs)):
        a = exact.step(obs[t]).posterior
        b = pruned.step(obs[t]).posterior
        supports.append(pruned.last_support)
        tv = 0.5 * np.abs(a - b).sum()
        assert tv <= (t + 1) * prune_mass / cfg.likelihood_floor
    # pruning actually engages once converged
    assert min(supports[10:]) < exact.model.n_states // 4


def test_start_row_prior_and_validation():
    mp, row_starts, lens, _, route, obs, _ = synthetic(8)
    prior = np.zeros(len(row_starts))
    prior[3] = 1.0
    loc = OnlineLocaliser(mp, row_starts, LIK, LocaliserConfig(), start_row_prior=prior)
    res = loc.step(obs[0])
    assert row_starts[3] <= res.best_tree < row_starts[3] + lens[3]
    assert res.probability == pytest.approx(res.posterior.max())
    with pytest.raises(ValueError):
        OnlineLocaliser(mp, row_starts, LIK, start_row_prior=np.ones(3))
    with pytest.raises(ValueError):
        LocaliserConfig(p_self=-0.1)
    with pytest.raises(ValueError):
        localise_online(mp, row_starts, obs, LIK, gear=np.ones(2))


def test_segmentation_errors_offline_directed():
    """Splits, merges and missed trees in the query (Sec. 4.4 definitions of correct)."""
    mp, row_starts, _, prof, route, _, rng = synthetic(9)
    sigs, ok_sets = [], []
    i = 0
    while i < route.size:
        u = rng.random()
        tree = route[i]
        if u < 0.05 and i + 1 < route.size:  # merge with the next tree
            a, b = noisy_copy(prof[tree], rng), noisy_copy(prof[route[i + 1]], rng)
            sigs.append(np.concatenate([a, b]))
            ok_sets.append({tree, route[i + 1]})
            i += 2
            continue
        if u < 0.10:  # split
            s = noisy_copy(prof[tree], rng)
            cut = s.size // 2
            sigs += [s[:cut], s[cut:]]
            ok_sets += [{tree}, {tree}]
        elif u < 0.15:  # missed
            pass
        else:
            sigs.append(noisy_copy(prof[tree], rng))
            ok_sets.append({tree})
        i += 1
    best, _ = _tp(
        localise_offline(mp, row_starts, Signatures.from_list(sigs), LIK, LocaliserConfig())
    )
    ratio = np.mean([b in ok for b, ok in zip(best, ok_sets, strict=True)])
    print(f"offline directed with 15% segmentation errors: {ratio:.3f}")
    assert ratio >= 0.85


def test_noise_model_sensitivity_is_graceful():
    # a likelihood from a noisier model still localises paper-noise data
    lik = default_match_likelihood(NoiseModel(height_noise_m=0.5, n_pairs=1000))
    mp, row_starts, _, _, route, obs, _ = synthetic(10)
    best, _ = _tp(localise_offline(mp, row_starts, obs, lik, LocaliserConfig()))
    assert np.mean(best == route) >= 0.95


@pytest.mark.parametrize("scale", ["raw", "per_slice"])
def test_emission_is_likelihood_of_eq2(scale):
    from treeloc.likelihood import CalibrationConfig, scale_differences
    from treeloc.signatures import signature_difference_one_vs_many

    lik = default_match_likelihood(NoiseModel(n_pairs=300), CalibrationConfig(scale=scale))
    mp, row_starts, _, _, route, obs, _ = synthetic(11, n_rows=4, route_rows=(1,))
    model = MapModel(mp, row_starts, lik, LocaliserConfig(direction="mirrored"))
    o = obs[3]
    e = model.emission(o)
    n = len(mp)
    for half, ref in ((slice(0, n), mp), (slice(n, 2 * n), mp.mirrored())):
        d = scale_differences(signature_difference_one_vs_many(o, ref), o.size, ref.lengths, scale)
        np.testing.assert_allclose(e[half], np.maximum(lik(d), model.floor), rtol=1e-9)
    states = np.array([0, 5, n + 7, 2 * n - 1, 5])
    np.testing.assert_allclose(model.emission_subset(o, states), e[states], rtol=1e-12)
    g = model.emission(o, gear=-1)
    assert np.all(g[:n] == 0) and np.allclose(g[n:], e[n:])
