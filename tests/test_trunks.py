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
