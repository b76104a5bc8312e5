"""The lateral offset of the scanned trunk line, estimated from a pass's hits."""

from __future__ import annotations

import numpy as np
import pytest

from treeloc.config import RowConfig
from treeloc.rows import estimate_line_offset, on_trunk_columns, trunk_counts

LINE_M = 3.6  # lateral offset of the scanned line
SPACING_M = 4.0  # trees along the row


def _trunks(
    rng: np.random.Generator, line_m: float, n: int, top_m: float, step_m: float
) -> list[np.ndarray]:
    """Hits on the near face of ``n`` trunks (0.2 m wide) from the ground up to ``top_m``."""
    out = []
    for k in range(n):
        s0 = SPACING_M * (k + 0.5) + rng.uniform(-0.2, 0.2)
        lean = rng.uniform(-0.08, 0.08)  # m of lateral shift per m of height
        h = np.arange(0.0, top_m, step_m)
        for ds in np.arange(-0.1, 0.1, 0.05):
            out.append(np.column_stack([s0 + ds + 0 * h, line_m + lean * h, h]))
    return out


def _skirt(rng: np.random.Generator, n: int) -> list[np.ndarray]:
    """Low canopy: a skirt of branches 0.45-1.3 m high, 2.4 m long along the row, whose near
    face, 1-2.2 m nearer the sensor than the trunk, wanders from tree to tree and bulges at
    mid-height. 40 % of the beams return from leaves some way into it; the others pass through (low
    branches are sparse)."""
    out = []
    for k in range(n):
        s0 = SPACING_M * (k + 0.5)
        bulge = LINE_M - rng.uniform(1.0, 2.2)
        ss, hh = np.meshgrid(np.arange(-1.2, 1.2, 0.05), np.arange(0.45, 1.3, 0.06))
        ss, hh = ss.ravel(), hh.ravel()
        face = bulge + 0.8 * np.abs(hh - 0.9) + 0.3 * (ss / 1.2) ** 2
        face += rng.exponential(0.35, ss.size)  # porous: beams go in before they return
        hit = rng.random(ss.size) < 0.4
        out.append(np.column_stack([s0 + ss[hit], face[hit], hh[hit]]))
    return out


def _ground(rng: np.random.Generator, length_m: float) -> np.ndarray:
    m = 20000
    lat = rng.uniform(0.5, 12.0, m)
    return np.column_stack([rng.uniform(0, length_m, m), lat, rng.normal(0.0, 0.03, m)])


def _pass(rng: np.random.Generator, skirt: bool, n: int = 15) -> tuple[np.ndarray, ...]:
    parts = [_ground(rng, n * SPACING_M)]
    parts += _trunks(rng, LINE_M, n, 1.3, 0.06)
    parts += _trunks(rng, 3 * LINE_M, n, 1.3, 0.19)  # the next line, sampled sparsely
    if skirt:
        parts += _skirt(rng, n)
    s, lateral, height = np.concatenate(parts).T
    return s, lateral, height


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_trunk_line_is_found_behind_a_low_canopy_skirt(seed: int) -> None:
    s, lateral, height = _pass(np.random.default_rng(seed), skirt=True)
    assert abs(estimate_line_offset(s, lateral, height) - LINE_M) < 0.2


def test_without_a_skirt_the_nearer_line_wins_over_the_next_one() -> None:
    s, lateral, height = _pass(np.random.default_rng(3), skirt=False)
    assert abs(estimate_line_offset(s, lateral, height) - LINE_M) < 0.2


def test_trunk_counts_count_each_trunk_once_and_no_wide_object() -> None:
    rng = np.random.default_rng(4)
    s, lateral, height = _pass(rng, skirt=True, n=12)
    # A parked trailer: a solid wall 0.3-1.3 m high, 4 m long, 1 m from the sensor.
    ws, wh = np.meshgrid(np.arange(20.0, 24.0, 0.05), np.arange(0.3, 1.3, 0.04))
    s = np.r_[s, ws.ravel()]
    lateral = np.r_[lateral, np.full(ws.size, 1.0)]
    height = np.r_[height, wh.ravel()]
    centres, counts = trunk_counts(s, lateral, height, RowConfig())
    at_line = counts[np.argmin(np.abs(centres - LINE_M))]
    assert at_line >= 10  # 12 trunks, a few split by the lean over the columns
    assert counts[np.abs(centres - 1.0) < 0.15].max() == 0
    assert abs(estimate_line_offset(s, lateral, height) - LINE_M) < 0.2


def test_without_any_trunk_the_canopy_stands_in() -> None:
    rng = np.random.default_rng(5)
    m = 5000
    s = rng.uniform(0, 60, m)
    lateral = 3.0 + rng.exponential(0.2, m)
    height = rng.uniform(1.6, 3.5, m)  # a hedge of crowns above, nothing below
    assert abs(estimate_line_offset(s, lateral, height) - 3.1) < 0.3


def test_hits_on_trunk_columns_are_the_trunks_not_the_skirt() -> None:
    rng = np.random.default_rng(6)
    trunks = np.concatenate(_trunks(rng, LINE_M, 10, 1.3, 0.06))
    skirt = np.concatenate(_skirt(rng, 10))
    s, lateral, height = np.concatenate([trunks, skirt]).T
    flag = on_trunk_columns(s, lateral, height)
    in_band = trunks[:, 2] >= RowConfig().trunk_band_m[0]
    assert flag[: len(trunks)][in_band].mean() > 0.9
    assert flag[len(trunks) :].mean() < 0.2


def test_trunk_centre_behind_its_near_face():
    """Hits on the sensor-facing half of a round trunk (scan lines evenly along the row) are
    put back at the trunk's centre: pi / 4 of the radius behind their mean."""
    from treeloc.pipeline import _largest_trunk

    r, centre_s, centre_lat = 0.12, 10.0, 3.6
    x = np.linspace(-r, r, 25)  # scan lines across the trunk
    lateral = centre_lat - np.sqrt(r**2 - x**2)  # lateral grows away from the sensor
    s_hit, lat_hit = np.repeat(centre_s + x, 4), np.repeat(lateral, 4)
    s0, l0 = _largest_trunk(s_hit, lat_hit, 0.4)
    s1, l1 = _largest_trunk(s_hit, lat_hit, 0.4, max_radius_m=0.2)
    assert s0 == pytest.approx(centre_s) and s1 == pytest.approx(centre_s)
    assert centre_lat - l0 > 0.08  # the face's mean: ~pi/4 r in front
    assert l1 == pytest.approx(centre_lat, abs=0.01)
    # A group wider than a trunk (a low branch beside it): the correction stops at 0.2 m.
    wide = np.r_[s_hit, centre_s + 0.9]
    _, l2 = _largest_trunk(wide, np.r_[lat_hit, lateral[0]], 1.0, max_radius_m=0.2)
    assert l2 - lat_hit.mean() <= 0.25 * np.pi * 0.2 + 0.01
