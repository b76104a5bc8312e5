"""Trunk positions (TreeConfig.trunk_method COLUMN): low canopy, a wrong line offset, hidden
trunks, leaning crowns, and individual simulated trees on every row side."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from treeloc.config import TreeConfig, TrunkMethod
from treeloc.pipeline import column_trunks, trunk_columns

LINE_M = 3.6


def _trunk(s_c: float, r: float = 0.12, line: float = LINE_M, top: float = 1.0) -> np.ndarray:
    """The sensor-facing half of a round trunk: scan lines 5 cm apart, beams 6 cm apart."""
    x = np.arange(-r + 0.01, r, 0.05)
    h = np.arange(0.02, top, 0.06)
    xx, hh = np.meshgrid(x, h)
    return np.column_stack([s_c + xx.ravel(), line - np.sqrt(r**2 - xx.ravel() ** 2), hh.ravel()])


def _low_canopy(rng: np.random.Generator, s_c: float, n: int, lat: float, bottom: float):
    """Foliage hanging low in front of the trunk line: hits scattered in depth (the beams
    enter the clump), ``bottom`` m above ground at the lowest."""
    return np.column_stack(
        [
            rng.uniform(s_c - 0.8, s_c + 0.8, n),
            lat + rng.exponential(0.25, n),
            rng.uniform(bottom, 1.6, n),
        ]
    )


def _crown(rng: np.random.Generator, s_c: float, n: int = 3000) -> np.ndarray:
    return np.column_stack(
        [rng.uniform(s_c - 2.0, s_c + 2.0, n), rng.uniform(2.0, 4.5, n), rng.uniform(1.2, 5, n)]
    )


def test_trunk_found_behind_low_canopy_with_more_hits() -> None:
    """A clump hanging in front of the trunk, with 3x its hits in the trunk band, is not taken
    for the trunk: its hits neither fill the band from the ground up nor lie at one depth."""
    rng = np.random.default_rng(1)
    trunk = _trunk(10.0)
    clump = _low_canopy(rng, 10.9, 3 * len(trunk), LINE_M - 0.3, 0.35)
    s, lat, h = np.vstack([trunk, clump, _crown(rng, 10.0)]).T
    cols = trunk_columns(s, lat, h)
    assert cols.n_hits.size and abs(cols.s_m[0] - 10.0) < 0.05
    assert np.all(np.abs(cols.s_m - 10.9) > 0.5)  # no candidate in the clump


def _pass(rng: np.random.Generator, trunks_s: list[float], hidden: set[int]):
    parts, segs, n = [], [], 0
    for i, s_c in enumerate(trunks_s):
        pts = [_crown(rng, s_c), _low_canopy(rng, s_c + 0.6, 300, LINE_M - 0.9, 0.3)]
        if i in hidden:  # the lowest canopy hides the trunk: a dense skirt down to the ground
            skirt = _low_canopy(rng, s_c, 2000, 0.0, 0.02)
            skirt[:, 1] = rng.uniform(LINE_M - 0.9, LINE_M - 0.6, len(skirt))
            pts.append(skirt)
        else:
            pts.append(_trunk(s_c))
        block = np.vstack(pts)
        parts.append(block)
        segs.append(np.arange(n, n + len(block)))
        n += len(block)
    s, lat, h = np.vstack(parts).T
    return s, lat, h, segs


@pytest.mark.parametrize("offset_error_m", [0.0, 0.6])
def test_trunks_on_the_pass_trunk_line_and_hidden_trunks_at_the_centre(
    offset_error_m: float,
) -> None:
    """The trunk line is where the pass's trunks stand, also when the estimated line offset is
    off by more than the tolerance; a segment whose trunk is hidden gets its centre on it."""
    rng = np.random.default_rng(2)
    trunks_s = [5.0, 11.2, 16.9, 23.0, 28.8, 35.1]
    # segment centres 0.4 m off the trunks (a crown's centre is not its trunk)
    centre = np.array(trunks_s) + 0.4
    s, lat, h, segs = _pass(rng, trunks_s, hidden={3})
    st, lt = column_trunks(s, lat, h, segs, centre, LINE_M - offset_error_m)
    seen = [0, 1, 2, 4, 5]
    assert np.abs(st[seen] - np.array(trunks_s)[seen]).max() < 0.05
    assert np.abs(lt[seen] - LINE_M).max() < 0.08  # centres, behind the hits' near face
    assert st[3] == pytest.approx(centre[3])
    assert abs(lt[3] - LINE_M) < 0.1


def test_leaning_crown_keeps_its_trunk_at_the_base() -> None:
    """A crown leaning 1.6 m along the row over its neighbour: the trunk is where it stands."""
    rng = np.random.default_rng(3)
    lean = _crown(rng, 11.6)
    pts = np.vstack([_trunk(10.0), lean, _low_canopy(rng, 11.0, 500, LINE_M - 0.5, 0.4)])
    s, lat, h = pts.T
    st, _ = column_trunks(s, lat, h, [np.arange(len(s))], np.array([11.3]), LINE_M)
    assert abs(st[0] - 10.0) < 0.05


def _side_errors(orchard_seed: int, method: TrunkMethod) -> dict[int, float]:
    from treeloc.experiments.truth import side_recall
    from treeloc.pipeline import build_tree_table, map_survey, pass_trees
    from treeloc.simulate import Scenario, simulate
    from treeloc.simulate.config import default_orchard_config

    cfg = default_orchard_config(Scenario.MAP, small=True, trees="individual")
    sim = simulate(Scenario.MAP, orchard_seed, small=True, orchard_config=cfg, rate_hz=20.0)
    res = map_survey(sim.survey)
    tcfg = TreeConfig(trunk_method=method)
    per = [pass_trees(p, res.survey, res.survey.sensor_side, tcfg) for p in res.passes]
    trees = build_tree_table(per, [p.row.row_id for p in res.passes])
    return side_recall(sim.truth, dataclasses.replace(res, trees=trees)).side_means()


@pytest.mark.parametrize("orchard_seed", [0, 1])
def test_individual_trees_trunks_on_every_side(orchard_seed: int) -> None:
    """Individual trees (low canopy, leaning and forked leaders): every row side's mean
    along-row trunk error within 0.15 m (the earlier RISING estimate: 0.29 / 0.16 m worst)."""
    worst = max(_side_errors(orchard_seed, TrunkMethod.COLUMN).values())
    assert worst < 0.15


def test_trunk_planted_off_the_line_is_kept() -> None:
    """A trunk 0.6 m behind its line (beyond the tolerance) with as many hits as the pass's
    other trunks is still the trunk, not its segment's centre."""
    rng = np.random.default_rng(4)
    trunks_s = [5.0, 11.2, 16.9, 23.0, 28.8]
    parts, segs, n = [], [], 0
    for i, s_c in enumerate(trunks_s):
        block = np.vstack([_crown(rng, s_c), _trunk(s_c, line=LINE_M + (0.6 if i == 2 else 0.0))])
        parts.append(block)
        segs.append(np.arange(n, n + len(block)))
        n += len(block)
    s, lat, h = np.vstack(parts).T
    centre = np.array(trunks_s) + 0.5
    st, lt = column_trunks(s, lat, h, segs, centre, LINE_M)
    assert abs(st[2] - 16.9) < 0.05 and abs(lt[2] - (LINE_M + 0.6)) < 0.08
    off = TreeConfig(trunk_off_line_min_hits_ratio=0.0)
    assert column_trunks(s, lat, h, segs, centre, LINE_M, off)[0][2] == pytest.approx(centre[2])


def _box_sum_reference(a: np.ndarray, half: tuple[int, int]) -> np.ndarray:
    """Box sums by running sums over whole numpy grids (the tree stage's code until the
    numba kernel; an independent way to the same numbers)."""
    for axis, w in enumerate(half):
        c = np.cumsum(a, axis=axis)
        pad = [(0, 0)] * a.ndim
        pad[axis] = (w + 1, w)
        c = np.pad(c, pad, mode="edge")
        c = np.moveaxis(c, axis, 0)
        c[: w + 1] = 0.0
        a = np.moveaxis(c[2 * w + 1 :] - c[: -(2 * w + 1)], 0, axis)
    return a


def _trunk_columns_reference(s, lat, h, cfg: TreeConfig):  # type: ignore[no-untyped-def]
    """trunk_columns as numpy grids, bincounts and box sums: (s_m, lateral_m, n_hits, lo, hi)."""
    lo_h, hi_h = cfg.trunk_band_m
    band = (h > lo_h) & (h < hi_h)
    s, lat, h = s[band], lat[band], h[band]
    if s.size < cfg.trunk_min_hits:
        return tuple(np.zeros(0) for _ in range(5))
    g = cfg.trunk_grid_m
    s0, l0 = float(s.min()), float(lat.min())
    i = np.floor((s - s0) / g).astype(np.int64)
    j = np.floor((lat - l0) / g).astype(np.int64)
    n_bins = max(int(np.ceil((hi_h - lo_h) / cfg.trunk_cover_bin_m)), 1)
    k = np.minimum(np.floor((h - lo_h) / cfg.trunk_cover_bin_m).astype(np.int64), n_bins - 1)
    shape = (int(i.max()) + 1, int(j.max()) + 1)
    cell = i * shape[1] + j
    n_cells = shape[0] * shape[1]
    occ = np.bincount(cell * n_bins + k, minlength=n_cells * n_bins).astype(np.float64)
    occ = occ.reshape(*shape, n_bins)
    foot = np.bincount(cell[h < cfg.trunk_max_foot_m], minlength=n_cells).astype(np.float64)
    sum_s = np.bincount(cell, weights=s - s0, minlength=n_cells)
    sum_l = np.bincount(cell, weights=lat - l0, minlength=n_cells)
    half = (int(round(cfg.trunk_window_along_m / g)), int(round(cfg.trunk_window_lateral_m / g)))
    occ = _box_sum_reference(occ, half)
    n = occ.sum(axis=2)
    cover = (occ > 0.5).sum(axis=2) / n_bins
    ok = (cover >= cfg.trunk_min_cover - 1e-9) & (n >= cfg.trunk_min_hits - 0.5)
    ok &= _box_sum_reference(foot.reshape(shape), half) > 0.5
    w_s = _box_sum_reference(sum_s.reshape(shape), half)[ok]
    w_l = _box_sum_reference(sum_l.reshape(shape), half)[ok]
    n_ok = n[ok]
    ci = np.nonzero(ok)[0]
    by = np.argsort(-n_ok, kind="stable")
    lo_m = s0 + (ci - half[0]) * g
    return (
        (s0 + w_s / n_ok)[by],
        (l0 + w_l / n_ok)[by],
        np.rint(n_ok[by]),
        lo_m[by],
        (lo_m + (2 * half[0] + 1) * g)[by],
    )


@pytest.mark.parametrize("seed", range(6))
def test_trunk_columns_equal_the_numpy_grid_reference(seed: int) -> None:
    """The numba trunk windows are the numbers of whole-grid numpy bincounts and box sums
    (exactly, in the same order), on trunks, low canopy and crowns of random sizes, for
    several grid and window settings."""
    rng = np.random.default_rng(seed)
    cfg = TreeConfig(
        trunk_grid_m=float(rng.choice([0.03, 0.05, 0.1])),
        trunk_window_along_m=float(rng.choice([0.1, 0.2, 0.35])),
        trunk_window_lateral_m=float(rng.choice([0.05, 0.1, 0.2])),
        trunk_min_cover=float(rng.choice([0.5, 0.75, 1.0])),
        trunk_min_hits=int(rng.integers(1, 8)),
    )
    parts = [_trunk(10.0 + rng.uniform(-1, 1), r=rng.uniform(0.05, 0.2)) for _ in range(3)]
    parts += [_low_canopy(rng, 10.5, int(rng.integers(0, 400)), LINE_M - 0.4, 0.1)]
    parts += [_crown(rng, 10.0, int(rng.integers(0, 2000)))]
    s, lat, h = np.vstack(parts).T
    got = trunk_columns(s, lat, h, cfg)
    want = _trunk_columns_reference(s, lat, h, cfg)
    assert got.n_hits.size == want[0].size and got.n_hits.size > 0
    for a, b in zip((got.s_m, got.lateral_m, got.n_hits, got.lo_m, got.hi_m), want, strict=True):
        np.testing.assert_array_equal(a, b)


def test_trunk_columns_of_too_few_hits_are_none() -> None:
    s, lat, h = _trunk(5.0)[:2].T
    assert trunk_columns(s, lat, h, TreeConfig(trunk_min_hits=3)).n_hits.size == 0
    s, lat, h = _trunk(5.0).T
    assert trunk_columns(s, lat, h + 5.0).n_hits.size == 0  # all above the trunk band
