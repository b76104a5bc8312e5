"""The ground model's numba kernels give the numbers of the numpy / scipy.ndimage code they
replaced (lowest return per cell, bilinear height), to the last bit."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import ndimage

from treeloc.config import GroundConfig
from treeloc.ground import GroundModel, fit_ground, height_above_ground


def _reference_lowest(s, lateral, z, s0, l0, c):  # type: ignore[no-untyped-def]
    i = ((s - s0) / c).astype(np.int64)
    j = ((lateral - l0) / c).astype(np.int64)
    shape = (int(i.max()) + 1, int(j.max()) + 1)
    low = np.full(shape[0] * shape[1], np.inf)
    np.minimum.at(low, i * shape[1] + j, z)
    return low.reshape(shape)


def _reference_height_at(m: GroundModel, s, lateral):  # type: ignore[no-untyped-def]
    fi = np.clip((s - m.s0) / m.cell_m - 0.5, 0, m.z.shape[0] - 1)
    fj = np.clip((lateral - m.l0) / m.cell_m - 0.5, 0, m.z.shape[1] - 1)
    return ndimage.map_coordinates(m.z, np.vstack([fi, fj]), order=1, mode="nearest")


def _pass_points(seed: int, n: int = 20_000):  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(seed)
    s = rng.uniform(-0.3, 40.0, n)
    lateral = rng.uniform(-2.0, 6.5, n)
    ground = 0.05 * s + 0.1 * np.sin(lateral)
    canopy = rng.random(n) < 0.4  # returns from trunks and crowns above the ground
    z = ground + np.where(canopy, rng.uniform(0.3, 3.0, n), rng.normal(0, 0.01, n))
    return s, lateral, z


@pytest.mark.parametrize("cfg", [GroundConfig(), GroundConfig(cell_m=0.7, neighbourhood_cells=4)])
def test_ground_kernels_match_the_scipy_reference(cfg: GroundConfig) -> None:
    from treeloc._ground_kernels import lowest_per_cell

    s, lateral, z = _pass_points(3)
    s0, l0 = float(np.floor(s.min())), float(np.floor(lateral.min()))
    low = lowest_per_cell(s, lateral, z, s0, l0, cfg.cell_m)
    np.testing.assert_array_equal(low, _reference_lowest(s, lateral, z, s0, l0, cfg.cell_m))
    height, model = height_above_ground(s, lateral, z, cfg)
    # outside the grid too: clamped at its edges
    qs = np.concatenate([s, [-5.0, 100.0, s0, s0 + 0.5 * cfg.cell_m]])
    ql = np.concatenate([lateral, [-9.0, 20.0, l0, l0 + 0.5 * cfg.cell_m]])
    np.testing.assert_array_equal(model.height_at(qs, ql), _reference_height_at(model, qs, ql))
    np.testing.assert_array_equal(height, z - _reference_height_at(model, s, lateral))


def test_ground_follows_the_slope_under_the_canopy() -> None:
    s, lateral, z = _pass_points(5)
    model = fit_ground(s, lateral, z, GroundConfig())
    truth = 0.05 * s + 0.1 * np.sin(lateral)
    inside = (s > 2) & (s < 38) & (lateral > 0) & (lateral < 4.5)
    assert np.abs(model.height_at(s, lateral) - truth)[inside].max() < 0.1


@settings(max_examples=200, deadline=None)
@given(
    shape=st.tuples(st.integers(1, 12), st.integers(1, 12)),
    size=st.integers(1, 9),
    levels=st.integers(1, 50),
    seed=st.integers(0, 2**32 - 1),
)
def test_the_median_filter_is_ndimages(
    shape: tuple[int, int], size: int, levels: int, seed: int
) -> None:
    """Grids smaller and larger than the window, odd and even windows, many ties (few
    levels) and none: scipy.ndimage's numbers, exactly."""
    from treeloc.ground import median_filter_nearest

    rng = np.random.default_rng(seed)
    z = rng.integers(0, levels, shape).astype(np.float64) + rng.normal(
        0, 1e-3 * (levels > 25), shape
    )
    z[rng.random(shape) < 0.1] = np.inf  # cells no point fell in, as the grid has them
    want = ndimage.median_filter(z, size=size, mode="nearest")
    np.testing.assert_array_equal(median_filter_nearest(z, size), want)
