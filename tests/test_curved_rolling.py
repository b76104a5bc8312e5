"""Curved lines and rolling terrain (issue 14 item 3): one row pass per side, and the trees
found as on straight lines over a gentle slope.

A pass follows a gentle bend (it ends only where the path bends like a turn), and its
along/lateral coordinates are arc length along the pass's path and distance along its local
normal (``rows.row_coordinates``, inverted by ``RowPass.to_xy``), so trunks land on the trees.
"""

from __future__ import annotations

from functools import cache

import numpy as np
from scipy.optimize import linear_sum_assignment

from treeloc.pipeline import map_survey
from treeloc.simulate import Scenario, simulate
from treeloc.simulate.config import ROLLING_TERRAIN, default_orchard_config

#: a detection is of a truth tree of its side when its trunk is within this (m)
REACH_M = 1.5


@cache
def _run(curve_radius_m: float | None, rolling: bool) -> tuple[int, int, int, int]:
    """(truth passes, found passes, truth trees, trees found) on one small ``map`` survey."""
    cfg = default_orchard_config(Scenario.MAP, small=True).model_copy(
        update={"curve_radius_m": curve_radius_m, **(ROLLING_TERRAIN if rolling else {})}
    )
    sim = simulate(Scenario.MAP, orchard_seed=0, seed=0, small=True, orchard_config=cfg)
    res = map_survey(sim.survey)
    tr, ps, ob = sim.truth.trees, sim.truth.passes, sim.truth.observations
    kind = np.asarray(tr["kind"])
    oxy = np.column_stack([np.asarray(tr["orchard_x"], float), np.asarray(tr["orchard_y"], float)])
    t0, t1 = np.asarray(ps["t_start"], float), np.asarray(ps["t_end"], float)
    owner: dict[int, list[int]] = {}
    for p in res.passes:  # each found pass belongs to the truth pass it overlaps most
        over = np.minimum(t1, p.row.t_end) - np.maximum(t0, p.row.t_start)
        if over.max() > 0:
            owner.setdefault(int(np.argmax(over)), []).append(p.row.row_id)
    trees = res.trees
    origin = np.asarray(res.survey.origin, float)[:2]
    n_truth = found = 0
    for j in range(len(t0)):
        sel = np.asarray(ob["pass_id"]) == j
        ids = np.asarray(ob["tree_id"])[sel].astype(int)
        time = np.asarray(ob["time"], float)[sel]
        ids, time = ids[kind[ids] != "missing"], time[kind[ids] != "missing"]
        xy = sim.truth.frame.from_orchard(oxy[ids], time) - origin
        det = np.flatnonzero(np.isin(trees.row_id, owner.get(j, [])))
        d = np.hypot(trees.x[det][:, None] - xy[None, :, 0], trees.y[det][:, None] - xy[None, :, 1])
        r, c = linear_sum_assignment(np.where(d <= REACH_M, d, 1e6))
        n_truth += len(ids)
        found += int(np.sum(d[r, c] <= REACH_M))
    return len(t0), len(res.passes), n_truth, found


def test_rolling_terrain_one_pass_per_side_trees_as_on_a_gentle_slope():
    n_sides, n_passes, n_trees, found = _run(None, rolling=True)
    _, _, n_flat, found_flat = _run(None, rolling=False)
    assert n_passes == n_sides
    assert n_trees == n_flat and n_trees >= 40
    # at most one tree more missed than over the gentle slope of the same orchard
    assert found >= found_flat - 1 and found / n_trees >= 0.95, (found, found_flat, n_trees)


def test_curved_lines_on_rolling_terrain_one_pass_per_side_trees_as_on_straight_lines():
    n_sides, n_passes, n_trees, found = _run(150.0, rolling=True)
    _, _, n_flat, found_flat = _run(None, rolling=False)
    assert n_passes == n_sides
    assert n_trees == n_flat
    assert found >= found_flat - 1, (found, found_flat, n_trees)
