"""Slice features against a plain-Python oracle, and properties.

Timings are in ``benchmarks/bench_segment.py``.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

import treeloc.slices as slices_mod
from treeloc.slices import SliceConfig, compute_slices, moving_average, slice_of


def _oracle(s, lat, h, cfg, s_lo, n_slices):
    """Per-point loops, sets of voxel tuples: independent of the vectorised code."""
    w, e = cfg.slice_width_m, cfg.voxel_edge_m
    height = [0.0] * n_slices
    count = [0] * n_slices
    voxels = [set() for _ in range(n_slices)]
    for si, li, hi in zip(s, lat, h, strict=True):
        k = math.floor((si - s_lo) / w)
        if k == n_slices and si <= s_lo + n_slices * w + 1e-12:
            k = n_slices - 1
        if k < 0 or k >= n_slices:
            continue
        count[k] += 1
        height[k] = max(height[k], hi)
        if hi > cfg.volume_min_height_m:
            local = (si - s_lo) / w - k
            voxels[k].add(
                (
                    min(int(local * w / e), math.ceil(w / e - 1e-9) - 1),
                    math.floor(li / e),
                    math.floor(hi / e),
                )
            )
    volume = [len(v) * e**3 for v in voxels]
    return np.array(height), np.array(volume), np.array(count)


@pytest.mark.parametrize("dense", [True, False])
@pytest.mark.parametrize("seed", range(6))
def test_against_oracle(seed, dense, monkeypatch):
    if not dense:
        monkeypatch.setattr(slices_mod, "_DENSE_VOXEL_LIMIT", 0)
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 3000))
    s = rng.uniform(-3, 12, n)
    lat = rng.normal(2.0, 1.0, n)
    h = rng.uniform(-0.2, 6.0, n)
    cfg = SliceConfig(voxel_edge_m=[0.2, 0.1, 0.3, 0.05, 0.2, 0.15][seed])
    use_range = seed % 2 == 1
    s_range = (0.0, 10.0) if use_range else None
    f = compute_slices(s, lat, h, cfg, s_range=s_range)
    s_lo = 0.0 if use_range else s.min()
    s_hi = 10.0 if use_range else s.max()
    n_slices = max(1, math.ceil((s_hi - s_lo) / cfg.slice_width_m - 1e-9))
    ref_h, ref_v, ref_n = _oracle(s, lat, h, cfg, s_lo, n_slices)
    print(f"seed={seed} n={n} T={f.n_slices}")
    assert f.n_slices == n_slices
    assert f.s0_m == pytest.approx(s_lo)
    np.testing.assert_allclose(f.height, ref_h)
    np.testing.assert_allclose(f.volume, ref_v, atol=1e-12)
    np.testing.assert_array_equal(f.n_points, ref_n)
    # Oracle: per-slice means over the observed slices of each window, edges held constant.
    obs = ref_n > 0
    vol_p = np.pad(ref_v, 50, mode="edge")
    obs_p = np.pad(obs, 50, mode="edge")

    def ma(k):
        r = np.full(n_slices, np.nan)
        for i in range(n_slices):
            win = slice(i + 50 - k // 2, i + 50 + k // 2 + 1)
            if obs_p[win].any():
                r[i] = vol_p[win][obs_p[win]].mean()
        return r

    ref_dma = ma(21) - ma(3)
    np.testing.assert_allclose(f.dma, np.where(np.isfinite(ref_dma), ref_dma, 0.0), atol=1e-12)


def test_solid_block_volume_and_dip():
    # A dense box 1 m deep and 2 m tall over 0-4 m and 5-9 m, sparse between: dma > 0 in the
    # dip, height and volume exact.
    rng = np.random.default_rng(7)
    n = 200_000
    s = rng.uniform(0, 9, n)
    lat = rng.uniform(0.0, 1.0, n)
    h = rng.uniform(0.2, 2.2, n)
    dip = (s > 4) & (s < 5)
    h[dip] = rng.uniform(0.2, 1.2, dip.sum())
    f = compute_slices(s, lat, h, SliceConfig(), s_range=(0.0, 9.0))
    assert f.n_slices == 45
    inside = np.r_[0:20, 25:45]
    np.testing.assert_allclose(f.volume[inside], 5 * 10 * 0.008, rtol=1e-12)
    np.testing.assert_allclose(f.volume[20:25], 5 * 5 * 0.008, rtol=1e-12)
    np.testing.assert_allclose(f.height[inside], 2.2, atol=0.01)
    assert f.dma[22] > 0.1 and f.dma[22] == f.dma.max()


def test_empty_slices_and_inputs():
    f = compute_slices(np.array([0.05, 0.95]), np.zeros(2), np.array([3.0, -0.5]))
    assert f.n_slices == 5
    np.testing.assert_array_equal(f.n_points, [1, 0, 0, 0, 1])
    np.testing.assert_array_equal(f.height, [3.0, 0, 0, 0, 0])
    empty = compute_slices(np.zeros(0), np.zeros(0), np.zeros(0))
    assert empty.n_slices == 0
    ranged = compute_slices(np.zeros(0), np.zeros(0), np.zeros(0), s_range=(0.0, 1.0))
    assert ranged.n_slices == 5 and ranged.volume.sum() == 0
    with pytest.raises(ValueError):
        compute_slices(np.zeros(3), np.zeros(2), np.zeros(3))
    with pytest.raises(ValueError):
        compute_slices(np.array([np.nan]), np.zeros(1), np.zeros(1))


def test_config_validation():
    with pytest.raises(ValidationError):
        SliceConfig(slice_width_m=0.0)
    with pytest.raises(ValidationError):
        SliceConfig(dma_broad_m=0.4, dma_narrow_m=0.6)
    cfg = SliceConfig()
    with pytest.raises(ValidationError):
        cfg.slice_width_m = 0.3  # frozen


def test_slice_of():
    f = compute_slices(np.array([0.0, 1.0]), np.zeros(2), np.ones(2), s_range=(0.0, 1.0))
    assert slice_of(0.0, f) == 0
    assert slice_of(0.199, f) == 0
    assert slice_of(0.2, f) == 1
    assert slice_of(-0.01, f) == -1
    assert slice_of(1.0, f) == -1
    np.testing.assert_array_equal(slice_of(np.array([0.5, 0.99, 5.0]), f), [2, 4, -1])
    centres = f.centres_m()
    np.testing.assert_array_equal(slice_of(centres, f), np.arange(5))


def test_moving_average_window():
    x = np.zeros(21)
    x[10] = 1.0
    ma = moving_average(x, 0.6, 0.2)
    np.testing.assert_allclose(ma[9:12], 1 / 3)
    assert ma.sum() == pytest.approx(1.0)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 400))
def test_properties_permutation_and_bounds(seed, n):
    rng = np.random.default_rng(seed)
    s = rng.uniform(0, 20, n)
    lat = rng.uniform(0, 3, n)
    h = rng.uniform(-0.3, 7, n)
    f = compute_slices(s, lat, h)
    perm = rng.permutation(n)
    g = compute_slices(s[perm], lat[perm], h[perm])
    np.testing.assert_array_equal(f.height, g.height)
    np.testing.assert_array_equal(f.volume, g.volume)
    np.testing.assert_array_equal(f.n_points, g.n_points)
    assert f.n_points.sum() == n
    assert np.all(f.volume <= f.n_points * 0.2**3 + 1e-12)
    assert np.all(f.height >= 0) and np.all(f.height <= max(h.max(), 0.0) + 1e-12)
    assert np.all(np.isfinite(f.dma))
