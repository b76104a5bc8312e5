"""Curved lines and rolling terrain (issue 14 item 3): one row pass per side, and the trees
found as on straight lines over a gentle slope.

A pass follows a gentle bend (it ends only where the path bends like a turn), and its
along/lateral coordinates are arc length along the pass's path and distance along its local
normal (``rows.row_coordinates``, inverted by ``RowPass.to_xy``), so trunks land on the trees.
"""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest

from treeloc.experiments.truth import SideRecall, side_recall
from treeloc.pipeline import map_survey
from treeloc.simulate import Scenario, simulate
from treeloc.simulate.config import ROLLING_TERRAIN, default_orchard_config

#: a detection is of a truth tree of its side when its trunk is within this (m)
REACH_M = 1.5


@cache
def _run(curve_radius_m: float | None, rolling: bool) -> SideRecall:
    """Passes and trees found per side of one small ``map`` survey (orchard 0, seed 0)."""
    cfg = default_orchard_config(Scenario.MAP, small=True).model_copy(
        update={"curve_radius_m": curve_radius_m, **(ROLLING_TERRAIN if rolling else {})}
    )
    sim = simulate(Scenario.MAP, orchard_seed=0, seed=0, small=True, orchard_config=cfg)
    return side_recall(sim.truth, map_survey(sim.survey), reach_m=REACH_M)


def test_rolling_terrain_one_pass_per_side_trees_as_on_a_gentle_slope():
    rolling, flat = _run(None, rolling=True), _run(None, rolling=False)
    assert rolling.n_passes == rolling.n_sides
    assert rolling.n_trees == flat.n_trees and rolling.n_trees >= 40
    # at most one tree more missed than over the gentle slope of the same orchard
    found, n_trees = rolling.n_found, rolling.n_trees
    assert found >= flat.n_found - 1 and found / n_trees >= 0.95, (found, flat.n_found, n_trees)


# bending towards the sensor side and away from it
@pytest.mark.parametrize("radius_m", [150.0, -150.0])
def test_curved_lines_on_rolling_terrain_one_pass_per_side_trees_as_on_straight_lines(
    radius_m: float,
):
    curved, flat = _run(radius_m, rolling=True), _run(None, rolling=False)
    assert curved.n_passes == curved.n_sides
    assert curved.n_trees == flat.n_trees
    assert curved.n_found >= flat.n_found - 1, (curved.n_found, flat.n_found, curved.n_trees)
    # the trunks land on the trees as on straight lines (one heading per pass put them up to
    # a metre along the row from the trunk)
    assert curved.error_m.mean() <= max(0.2, flat.error_m.mean() + 0.05), curved.error_m.mean()
    assert np.percentile(curved.error_m, 90) <= 0.5
