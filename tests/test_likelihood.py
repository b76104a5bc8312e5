"""Match likelihood: calibration, default from the noise model, self-calibration."""

from __future__ import annotations

import numpy as np
import pytest

from treeloc.calibration import SelfCalibrationMethod, self_calibrate
from treeloc.likelihood import (
    CalibrationConfig,
    DifferenceScale,
    MatchLikelihood,
    NoiseModel,
    calibrate,
    default_match_likelihood,
    noisy_copy,
    scale_differences,
    simulate_same_tree_differences,
    typical_profiles,
)
from treeloc.signatures import Signatures, signature_difference


def test_calibrate_is_one_minus_ecdf_and_floored():
    rng = np.random.default_rng(0)
    same = rng.gamma(4.0, 0.1, size=5000)
    lik = calibrate(same, cfg=CalibrationConfig(n_quantiles=201, floor_relative=1e-3))
    x = np.linspace(0, same.max() * 1.5, 400)
    got = lik(x)
    want = np.maximum(1.0 - np.searchsorted(np.sort(same), x, side="right") / same.size, 1e-3)
    assert np.max(np.abs(got - want)) < 1.5 / 200
    assert np.all(np.diff(got) <= 1e-15)  # monotone non-increasing
    assert got.min() == pytest.approx(1e-3)
    assert lik(np.array([-1.0]))[0] == 1.0
    assert lik(np.array([1e9]))[0] == 1e-3
    assert np.all(lik(x) > 0)


def test_interp_matches_numpy():
    rng = np.random.default_rng(1)
    lik = calibrate(rng.uniform(0, 1, 300), cfg=CalibrationConfig(n_quantiles=50))
    x = rng.uniform(-0.2, 1.2, 1000)
    want = np.maximum(np.interp(x, lik.d, lik.value, right=lik.floor), lik.floor)
    np.testing.assert_allclose(lik(x), want, atol=1e-12)
    assert lik(x.reshape(10, 100)).shape == (10, 100)


def test_table_round_trip():
    lik = default_match_likelihood()
    table = lik.to_table()
    assert set(table) == {"d", "value", "floor", "scale"}
    back = MatchLikelihood.from_table(table)
    np.testing.assert_array_equal(back.d, lik.d)
    np.testing.assert_array_equal(back.value, lik.value)
    assert back.floor == lik.floor and back.scale == lik.scale


def test_validation():
    with pytest.raises(ValueError):
        MatchLikelihood(np.array([0.0, 1.0]), np.array([0.5, 1.0]), 1e-3)
    with pytest.raises(ValueError):
        calibrate(np.array([1.0]))
    with pytest.raises(ValueError):
        calibrate(np.array([2.0, 3.0, 4.0]), different_diffs=np.array([1.0, 1.5]))


def test_default_is_deterministic_and_plausible():
    per = DifferenceScale.PER_SLICE
    a = simulate_same_tree_differences(NoiseModel(n_pairs=500), per)
    b = simulate_same_tree_differences(NoiseModel(n_pairs=500), per)
    np.testing.assert_array_equal(a, b)
    # two copies with 0.25 m noise each: per-slice |N(0, 0.35)| has mean 0.28, boundaries add some
    assert 0.2 < np.median(a) < 0.6
    raw = simulate_same_tree_differences(NoiseModel(n_pairs=500), DifferenceScale.RAW)
    assert 4.0 < np.median(raw) < 16.0
    # noiseless model: copies identical up to boundary jitter of 0 -> differences 0
    z = simulate_same_tree_differences(
        NoiseModel(n_pairs=50, height_noise_m=0.0, boundary_noise_slices=0.0)
    )
    np.testing.assert_allclose(z, 0.0)


def test_same_smaller_than_different():
    rng = np.random.default_rng(2)
    prof = typical_profiles(300, rng)
    a = [noisy_copy(p, rng) for p in prof]
    b = [noisy_copy(p, rng) for p in prof]
    same = np.array([signature_difference(x, y) for x, y in zip(a, b, strict=True)])
    diff = np.array([signature_difference(a[i], b[(i + 1) % 300]) for i in range(300)])
    assert np.median(same) < 0.6 * np.median(diff)
    lik = calibrate(same, diff, CalibrationConfig(scale=DifferenceScale.RAW))
    # most different-tree pairs get a small likelihood, most same-tree pairs a large one
    assert np.mean(lik(diff) < 0.05) > 0.5
    assert np.mean(lik(same) > 0.05) > 0.9


def test_scale_differences():
    raw = np.array([10.0, 10.0])
    np.testing.assert_allclose(
        scale_differences(raw, 20, np.array([25, 10]), DifferenceScale.PER_SLICE), [0.4, 0.5]
    )
    np.testing.assert_array_equal(scale_differences(raw, 20, 5, DifferenceScale.RAW), raw)


def _map_and_route(seed):
    rng = np.random.default_rng(seed)
    lens = rng.integers(20, 51, size=8)
    row_starts = np.concatenate([[0], np.cumsum(lens)[:-1]])
    prof = typical_profiles(int(lens.sum()), rng)
    mp = Signatures.from_list([noisy_copy(p, rng) for p in prof])
    route = np.concatenate([np.arange(row_starts[r], row_starts[r] + lens[r]) for r in (2, 5, 0)])
    obs = Signatures.from_list([noisy_copy(prof[i], rng) for i in route])
    truth_same = np.array([signature_difference(obs[t], mp[route[t]]) for t in range(len(route))])
    return mp, row_starts, obs, route, truth_same


@pytest.mark.parametrize("method", list(SelfCalibrationMethod))
def test_self_calibrate_finds_true_correspondences(method):
    mp, row_starts, obs, route, truth_same = _map_and_route(3)
    sc = self_calibrate(obs, mp, row_starts, method=method)
    correct = np.mean(sc.map_index == route[sc.obs_index])
    print(f"method={method} pairs={sc.obs_index.size} correct={correct:.3f}")
    assert sc.obs_index.size >= 0.5 * len(route)
    assert correct >= 0.98
    # the self-calibrated table is close to the truth-calibrated one (KS distance)
    truth = calibrate(truth_same)
    x = np.linspace(0, 40.0, 300)
    assert np.max(np.abs(sc.likelihood(x) - truth(x))) < 0.2


@pytest.mark.parametrize("method", list(SelfCalibrationMethod))
def test_self_calibration_on_a_reverse_pass_compares_mirrored_signatures(method):
    # a row driven in reverse: trees come in reverse order, each seen mirrored
    rng = np.random.default_rng(11)
    lens = np.array([30, 28, 32, 30])
    row_starts = np.concatenate([[0], np.cumsum(lens)[:-1]])
    prof = typical_profiles(int(lens.sum()), rng)
    mp = Signatures.from_list([noisy_copy(p, rng) for p in prof])
    rev = np.arange(row_starts[2], row_starts[2] + lens[2])[::-1]
    obs = Signatures.from_list([noisy_copy(prof[i], rng)[::-1] for i in rev])
    truth = np.array([signature_difference(obs[t], mp[rev[t]][::-1]) for t in range(rev.size)])
    sc = self_calibrate(obs, mp, row_starts, method=method)
    assert np.mean(sc.map_index == rev[sc.obs_index]) >= 0.95
    assert sc.reversed.mean() > 0.9
    # the same-tree differences are those of the mirrored comparison, not about 2x wider
    assert np.median(sc.same_diffs) == pytest.approx(np.median(truth[sc.obs_index]), rel=0.15)


def test_shipped_default_table_equals_the_computed_one():
    from treeloc.likelihood import _default_match_likelihood

    shipped = default_match_likelihood()
    computed = _default_match_likelihood(NoiseModel(), CalibrationConfig())
    np.testing.assert_allclose(shipped.d, computed.d, rtol=0, atol=1e-12)
    np.testing.assert_allclose(shipped.value, computed.value, rtol=0, atol=1e-15)
    assert shipped.floor == computed.floor and shipped.scale == computed.scale
