"""Turn-aware row transitions (TURN vs PAPER) and the fast online path against the exact filter.

A synthetic orchard with geometry: lines of trees 7 m apart, trees 5.5 m apart along a line;
every alley is a map row pass in both directions (one side of a line each). Query routes drive
some rows with U-turns between them, their trunks and headings expressed in a rotated, shifted
frame (odometry), so only relative motion can help.
"""

from __future__ import annotations

import numpy as np
import pytest

from treeloc.likelihood import default_match_likelihood, noisy_copy, typical_profiles
from treeloc.localise import (
    DirectionModel,
    LocaliserConfig,
    MapGeometry,
    MapModel,
    OnlineLocaliser,
    Transitions,
    Turn,
    TurnJump,
    localise_offline,
    localise_online,
    tree_turns,
)
from treeloc.signatures import Signatures

LIK = default_match_likelihood()
LINE_M = 7.0
TREE_M = 5.5


def orchard(seed: int, n_lines: int = 6, n_pos: int = 24):
    """Map rows: alley a (between lines a, a+1) driven +x (sees line a) and -x (sees line a+1).

    Returns (map signatures, row_starts, geometry, profiles, rows) where rows[r] = (alley, dir).
    """
    rng = np.random.default_rng(seed)
    trunk = np.stack(
        [
            np.add.outer(np.zeros(n_lines), np.arange(n_pos) * TREE_M)
            + rng.normal(0, 0.2, (n_lines, n_pos)),
            np.add.outer(np.arange(n_lines) * LINE_M, np.zeros(n_pos))
            + rng.normal(0, 0.1, (n_lines, n_pos)),
        ],
        axis=-1,
    )
    rows, xy, yaw, starts = [], [], [], []
    for a in range(n_lines - 1):
        for d in (1, -1):
            line = a if d == 1 else a + 1
            order = np.arange(n_pos) if d == 1 else np.arange(n_pos)[::-1]
            starts.append(sum(len(o) for o in xy))
            xy.append(trunk[line, order])
            rows.append((a, d))
            yaw.append(0.0 if d == 1 else np.pi)
    xy_all = np.concatenate(xy)
    prof = typical_profiles(xy_all.shape[0], rng)
    mp = Signatures.from_list([noisy_copy(p, rng) for p in prof])
    geo = MapGeometry(xy_all, np.array(yaw))
    return mp, np.array(starts), geo, prof, rows


def route(geo: MapGeometry, row_starts, prof, row_seq, rng, frame_deg=37.0, odo_noise_m=0.3):
    """Observations over whole rows ``row_seq``; their turns in a rotated, shifted frame."""
    n = geo.trunk_xy.shape[0]
    bounds = np.append(row_starts, n)
    states = np.concatenate([np.arange(bounds[r], bounds[r + 1]) for r in row_seq])
    pass_id = np.concatenate([np.full(bounds[r + 1] - bounds[r], k) for k, r in enumerate(row_seq)])
    th = np.deg2rad(frame_deg)
    rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    xy = (geo.trunk_xy[states] + rng.normal(0, odo_noise_m, (states.size, 2))) @ rot.T + [
        123.0,
        -45.0,
    ]
    heading = {k: float(geo.row_yaw[r] + th + rng.normal(0, 0.02)) for k, r in enumerate(row_seq)}
    turns = tree_turns(pass_id, xy[:, 0], xy[:, 1], heading)
    obs = Signatures.from_list([noisy_copy(prof[i], rng) for i in states])
    return obs, states, turns, pass_id


def test_turn_is_relative_motion_only():
    mp, starts, geo, prof, rows = orchard(0)
    a = route(geo, starts, prof, [2, 1], np.random.default_rng(5), frame_deg=0.0, odo_noise_m=0.0)[
        2
    ]
    b = route(
        geo, starts, prof, [2, 1], np.random.default_rng(5), frame_deg=-123.0, odo_noise_m=0.0
    )[2]
    ta, tb = a[24], b[24]  # first tree of the second pass
    assert all(t is None for i, t in enumerate(a) if i != 24)
    # the same motion in two frames: the same turn
    assert ta.forward_m == pytest.approx(tb.forward_m, abs=1e-9)
    assert ta.left_m == pytest.approx(tb.left_m, abs=1e-9)
    assert ta.yaw_change_rad == pytest.approx(tb.yaw_change_rad, abs=1e-9)
    # alley 1 +x (line 1 from above) then alley 0 -x (line 1 from below): a U-turn round the
    # line's last tree, so the first trunk of the new pass is the last trunk of the old one
    assert abs(abs(ta.yaw_change_rad) - np.pi) < 0.1
    assert np.hypot(ta.forward_m, ta.left_m) < 1.0


@pytest.mark.parametrize("direction", ["directed", "undirected", "mirrored"])
def test_turn_jump_weights(direction):
    mp, starts, geo, prof, rows = orchard(1)
    cfg = LocaliserConfig(direction=direction)
    model = MapModel(mp, starts, LIK, cfg, geometry=geo)
    n = model.n_trees
    # leaving row 2 (alley 1, +x) at its last tree; U-turn left into alley 1 -x (row 3), whose
    # first tree is the last tree of line 2, one line (7 m) to the left
    last = starts[3] - 1
    turn = Turn.between(geo.trunk_xy[last], 0.0, geo.trunk_xy[starts[3]], np.pi)
    jump = TurnJump(model, turn)
    indptr, targets, w = jump.weights(np.array([last, 5, starts[5] + 3]))
    # weights of a source are the odometry's likelihood: at most 1 - floor, all of it where a
    # tree sits exactly where the turn leads (the floor is a fixed share spread over the entries)
    sums = np.add.reduceat(w, indptr[:-1])
    assert jump.entry_share == cfg.turn_floor
    assert np.all(sums <= 1 - cfg.turn_floor + 1e-12)
    assert sums[0] == pytest.approx(1 - cfg.turn_floor, abs=1e-12)
    t0 = targets[indptr[0] : indptr[1]]
    w0 = w[indptr[0] : indptr[1]]
    assert t0[np.argmax(w0)] % n == starts[3]
    assert w0[t0 % n == starts[3]].sum() > 0.95 * (1 - cfg.turn_floor)
    # nothing can be predicted beyond the orchard's edge: a source with no target
    far = Turn(0.0, -100.0, 0.0)
    indptr, targets, w = TurnJump(model, far).weights(np.array([last]))
    assert indptr[-1] == 0


def _first_after_turn(best, states, pass_id, k=5):
    new = np.flatnonzero(np.diff(pass_id)) + 1
    sel = np.concatenate([np.arange(a, a + k) for a in new])
    return float(np.mean(best[sel] == states[sel]))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_turn_transitions_find_the_row_after_a_turn(seed):
    rng = np.random.default_rng(100 + seed)
    mp, starts, geo, prof, rows = orchard(seed)
    # alley 2 +x, U-turn into alley 1 -x, U-turn into alley 1 +x... (serpentine of one line)
    seq = [4, 3, 2, 1]
    obs, states, turns, pass_id = route(geo, starts, prof, seq, rng)
    ratio = {}
    for tr in Transitions:
        cfg = LocaliserConfig(direction="directed", transitions=tr)
        best = localise_online(mp, starts, obs, LIK, cfg, turns=turns, geometry=geo).tree
        ratio[tr] = _first_after_turn(best, states, pass_id)
    print(f"seed={seed} first 5 after each turn: {ratio}")
    assert ratio[Transitions.TURN] == 1.0
    assert ratio[Transitions.TURN] >= ratio[Transitions.PAPER]


def test_paper_transitions_ignore_turns():
    rng = np.random.default_rng(7)
    mp, starts, geo, prof, rows = orchard(3)
    obs, states, turns, pass_id = route(geo, starts, prof, [4, 3], rng)
    cfg = LocaliserConfig(direction="directed", transitions="paper")
    a = localise_online(mp, starts, obs, LIK, cfg, turns=turns, geometry=geo)
    b = localise_online(mp, starts, obs, LIK, cfg)
    np.testing.assert_array_equal(a.tree, b.tree)
    np.testing.assert_array_equal(a.probability, b.probability)


@pytest.mark.parametrize("seed", [8, 13, 14])
def test_wrong_odometry_recovers(seed):
    """Odometry pointing two alleys away: the floor on every entry lets the trees win.

    The exact filter always recovers. The pruned one drops the floor (within its bound) when
    the tree the odometry points to explains the first observation (c >= 2 floor / prune_mass)
    and then stays in that row until the next turn; otherwise it recovers as the exact one.
    """
    rng = np.random.default_rng(seed)
    mp, starts, geo, prof, rows = orchard(4)
    obs, states, turns, pass_id = route(geo, starts, prof, [4, 3], rng)
    t = int(np.flatnonzero(np.diff(pass_id))[0]) + 1
    good = turns[t]
    turns[t] = Turn(good.forward_m, good.left_m + 2 * LINE_M, good.yaw_change_rad)
    for prune_mass in (0.0, LocaliserConfig().prune_mass):
        cfg = LocaliserConfig(direction="directed", prune_mass=prune_mass)
        loc = OnlineLocaliser(mp, starts, LIK, cfg, geometry=geo)
        best, c_turn = [], None
        for k in range(len(obs)):
            r = loc.step(obs[k], None, turns[k], in_pass=k > 0 and turns[k] is None)
            best.append(r.best_tree)
            c_turn = float(np.exp(loc.last.log_scale)) if k == t else c_turn
        after = np.array(best[t : t + 24]) == states[t : t + 24]
        print(
            f"seed={seed} prune_mass={prune_mass}: c at the turn {c_turn:.3f}, correct after "
            f"{after.astype(int)}"
        )
        if prune_mass == 0 or c_turn < 2 * cfg.turn_floor / prune_mass:
            assert after[8:].all()


def test_kidnapped_start_with_turns_offline():
    rng = np.random.default_rng(9)
    mp, starts, geo, prof, rows = orchard(5)
    obs, states, turns, pass_id = route(geo, starts, prof, [6, 5, 4], rng)
    for tr in Transitions:
        cfg = LocaliserConfig(direction="mirrored", transitions=tr)
        gear = np.ones(len(obs), dtype=int)
        best = localise_offline(
            mp, starts, obs, LIK, cfg, gear=gear, turns=turns, geometry=geo
        ).tree
        print(f"{tr}: offline correct {np.mean(best == states):.3f}")
        assert np.mean(best == states) >= 0.97


def test_turns_need_geometry():
    mp, starts, geo, prof, rows = orchard(6)
    loc = OnlineLocaliser(mp, starts, LIK, LocaliserConfig(direction="directed"))
    loc.step(mp[0])
    with pytest.raises(ValueError, match="geometry"):
        loc.step(mp[1], turn=Turn(0.0, 7.0, np.pi))
    with pytest.raises(ValueError):
        MapModel(mp, starts, LIK, geometry=MapGeometry(geo.trunk_xy[:-1], geo.row_yaw))


# --- the fast online path against the exact filter -------------------------------------------


@pytest.mark.parametrize("direction", list(DirectionModel))
@pytest.mark.parametrize("transitions", list(Transitions))
@pytest.mark.parametrize("gear_known", [True, False])
def test_fast_path_equals_exact_filter_within_bound(direction, transitions, gear_known):
    """The pruned sparse filter against the exact one: each step's own bound holds and the
    accumulated difference stays within the sum of the steps' bounds (times a small factor)."""
    if gear_known and direction != "mirrored":
        pytest.skip("gear only selects blocks of the mirrored model")
    rng = np.random.default_rng(11)
    mp, starts, geo, prof, rows = orchard(7, n_lines=5, n_pos=20)
    obs, states, turns, pass_id = route(geo, starts, prof, [4, 3, 2, 5], rng)
    gear = np.ones(len(obs), dtype=int) if gear_known else [None] * len(obs)
    prune_mass = 1e-6
    exact = OnlineLocaliser(
        mp,
        starts,
        LIK,
        LocaliserConfig(direction=direction, transitions=transitions, prune_mass=0.0),
        geometry=geo,
    )
    fast = OnlineLocaliser(
        mp,
        starts,
        LIK,
        LocaliserConfig(direction=direction, transitions=transitions, prune_mass=prune_mass),
        geometry=geo,
    )
    bound_sum = 0.0
    supports = []
    for t in range(len(obs)):
        in_pass = t > 0 and turns[t] is None
        a = exact.step(obs[t], gear[t], turns[t], in_pass)
        b = fast.step(obs[t], gear[t], turns[t], in_pass)
        bound_sum += b.tv_bound
        tv = 0.5 * np.abs(a.posterior - b.posterior).sum()
        assert tv <= 4 * bound_sum + 1e-12, (t, tv, bound_sum)
        assert a.best_tree == b.best_tree or abs(a.probability - b.probability) < 1e-3
        supports.append(fast.last_support)
    print(
        f"{direction} {transitions} gear={gear_known}: accumulated bound {bound_sum:.2e}, "
        f"support {min(supports)}..{max(supports)} of {exact.model.n_states}"
    )
    assert min(supports) < exact.model.n_states / 4  # the sparse path ran


def test_in_pass_steps_keep_the_row_end_mass_in_the_row():
    """TURN with known passes: no row-end spread before the turn, so the support stays small."""
    rng = np.random.default_rng(12)
    mp, starts, geo, prof, rows = orchard(8)
    obs, states, turns, pass_id = route(geo, starts, prof, [4, 3], rng)
    sizes = {}
    for tr in Transitions:
        loc = OnlineLocaliser(
            mp, starts, LIK, LocaliserConfig(direction="directed", transitions=tr), geometry=geo
        )
        sup = []
        for t in range(len(obs)):
            r = loc.step(obs[t], None, turns[t], in_pass=t > 0 and turns[t] is None)
            sup.append(loc.last_support)
            assert tr is Transitions.PAPER or r.best_tree == states[t] or t < 5
        sizes[tr] = sup
    end = int(np.flatnonzero(np.diff(pass_id))[0]) + 1  # first tree after the turn
    print({tr.value: v[end - 6 : end + 6] for tr, v in sizes.items()})
    # the last trees of the first pass: TURN keeps a handful of states, PAPER spreads
    assert max(sizes[Transitions.TURN][12:end]) <= 20
    assert max(sizes[Transitions.PAPER][12:end]) > max(sizes[Transitions.TURN][12:end])


def test_localise_trees_on_a_simulated_survey(orchard):
    """TURN and PAPER through localise_trees on the small simulated orchard (map vs repeat)."""
    from treeloc.config import Mode, TreelocConfig
    from treeloc.io.mapfile import read_map
    from treeloc.io.survey import load_survey
    from treeloc.localise import localise_trees, survey_turns
    from treeloc.pipeline import map_survey

    tree_map = read_map(orchard["gpkg"])
    query = map_survey(load_survey(orchard["repeat"]), TreelocConfig())
    turns = survey_turns(query)
    changes = np.flatnonzero(np.diff(query.trees.row_id)) + 1
    assert [t for t, x in enumerate(turns) if x is not None] == changes.tolist()
    geo = MapGeometry.from_map(tree_map)
    assert (
        geo.trunk_xy.shape == (tree_map.n_trees, 2) and geo.row_yaw.size == tree_map.row_starts.size
    )
    for mode in Mode:
        res = {tr: localise_trees(tree_map, query, mode=mode, transitions=tr) for tr in Transitions}
        for m in res.values():
            assert len(m) == len(query.trees) and np.all(
                (m.probability > 0) & (m.probability <= 1 + 1e-9)
            )
        default = localise_trees(tree_map, query, mode=mode)
        np.testing.assert_array_equal(default.tree, res[Transitions.TURN].tree)


@pytest.mark.parametrize("transitions", ["turn", "paper"])
def test_cli_transitions_flag(orchard, tmp_path, transitions):
    import json

    from typer.testing import CliRunner

    from treeloc.cli import app

    out = tmp_path / "m.csv"
    res = CliRunner().invoke(
        app,
        [
            "localise",
            str(orchard["repeat"]),
            "-m",
            str(orchard["gpkg"]),
            "-o",
            str(out),
            "--mode",
            "online",
            "--transitions",
            transitions,
            "--quiet",
        ],
    )
    assert res.exit_code == 0, res.output
    record = json.loads((tmp_path / "m.csv.run.json").read_text())
    assert record["transitions"] == transitions
    assert record["config"]["localisation"]["transitions"] == transitions
    bad = CliRunner().invoke(
        app,
        [
            "localise",
            str(orchard["repeat"]),
            "-m",
            str(orchard["gpkg"]),
            "-o",
            str(tmp_path / "x.csv"),
            "--transitions",
            "sideways",
        ],
    )
    assert bad.exit_code == 2


# --- the turns experiment's library function ---------------------------------------------------


def _mapped(mp, starts, geo, row_seq, rng, prof, frame_deg=0.0):
    """A MappedSurvey of whole rows ``row_seq`` of the synthetic orchard (truth = state ids)."""
    from treeloc.experiments.perturb import RowObservation
    from treeloc.experiments.turns import MappedSurvey

    n = geo.trunk_xy.shape[0]
    bounds = np.append(starts, n)
    th = np.deg2rad(frame_deg)
    rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    rows, pid, xy, heading = [], [], [], {}
    for k, r in enumerate(row_seq):
        ids = np.arange(bounds[r], bounds[r + 1])
        sigs = [noisy_copy(prof[i], rng) for i in ids]
        heights = np.concatenate(sigs)
        stops = np.cumsum([s.size for s in sigs])
        rows.append(
            RowObservation(
                heights=heights,
                volumes=heights,
                starts=stops - [s.size for s in sigs],
                stops=stops,
                truth_ids=ids,
                row_key=int(r),
                gear=1,
            )
        )
        pid.append(np.full(ids.size, 10 + k))
        xy.append(geo.trunk_xy[ids] @ rot.T + [50.0, 60.0])
        heading[10 + k] = float(geo.row_yaw[r] + th)
    pass_id = np.concatenate(pid)
    return MappedSurvey(
        rows, pass_id, np.concatenate(xy), heading, np.ones(pass_id.size, dtype=np.int64)
    )


def test_turns_experiment_scores(tmp_path):
    from treeloc.experiments.turns import VARIANTS, TurnsResult, _positions, score_turns

    after, start = _positions(np.array([3, 3, 3, 4, 4, 4, 4, 4, 4, 4, 9]))
    np.testing.assert_array_equal(after, [0, 0, 0, 1, 1, 1, 1, 1, 0, 0, 1])
    np.testing.assert_array_equal(start, np.arange(11))
    rng = np.random.default_rng(21)
    mp, starts, geo, prof, rows = orchard(9, n_lines=5, n_pos=16)
    the_map = _mapped(mp, starts, geo, range(len(starts)), rng, prof)
    # the map made from its own survey: its geometry is the orchard's
    np.testing.assert_allclose(the_map.geometry().trunk_xy, geo.trunk_xy + [50.0, 60.0])
    queries = [
        ("repeat1", _mapped(mp, starts, geo, [4, 3, 2], rng, prof, frame_deg=70.0)),
        ("kidnap1", _mapped(mp, starts, geo, [6, 5], rng, prof, frame_deg=-20.0)),
    ]
    res = TurnsResult(seeds=1, small=True, scores=score_turns(the_map, queries))
    tab = res.table()
    assert set(tab) == {v.name for v in VARIANTS}
    on = tab["online turn"]
    assert on["after_turn"][1] == 3 * 5  # three turns, five trees each
    assert on["after_turn"][0] == 1.0 and on["overall"][0] >= 0.9
    assert tab["offline turn"]["overall"][0] >= 0.95
    # trees 6- of each survey: all but the first five observations of each of the two surveys
    n_obs = sum(int(s.scorable.sum()) for s in res.scores if s.variant == "online turn")
    first = sum(int(s.scorable[:5].sum()) for s in res.scores if s.variant == "online turn")
    assert on["after_start"][1] == n_obs - first
    text = res.format()
    assert (
        "first 5 after turn" in text
        and "target: online turn, first 5 after each turn >= 95%: met" in text
        and "target (gear unknown): online turn dir-unknown, whole surveys >= 98%:" in text
    )
    res.write(tmp_path)
    lines = (tmp_path / "turns.csv").read_text().splitlines()
    assert lines[0] == "survey,variant,obs,correct,scorable,after_turn"
    assert len(lines) == 1 + sum(s.correct.size for s in res.scores)
    assert (tmp_path / "turns.txt").read_text().startswith("Turns:")


def test_turn_jump_uses_the_heading_at_each_tree_where_the_map_has_it():
    # a row's mean heading 0.6 rad off its heading at its end trees (a curved row's): the
    # predicted entry misses; with the heading at each tree (MapGeometry.tree_yaw) it is found
    mp, starts, geo, prof, rows = orchard(1)
    per_tree = np.repeat(geo.row_yaw, np.diff(np.append(starts, geo.trunk_xy.shape[0])))
    last = starts[3] - 1
    turn = Turn.between(geo.trunk_xy[last], 0.0, geo.trunk_xy[starts[3]], np.pi)
    for tree_yaw, finds in ((None, False), (per_tree, True)):
        bent = MapGeometry(geo.trunk_xy, geo.row_yaw + 0.6, tree_yaw)
        model = MapModel(mp, starts, LIK, geometry=bent)
        indptr, targets, w = TurnJump(model, turn).weights(np.array([last]))
        hit = w[targets % model.n_trees == starts[3]].sum()
        assert (hit > 0.9 * (1 - model.cfg.turn_floor)) == finds, hit


@pytest.mark.parametrize("direction", list(DirectionModel))
def test_entry_emission_equals_emission_subset(direction):
    mp, starts, geo, prof, rows = orchard(9)
    model = MapModel(mp, starts, LIK, LocaliserConfig(direction=direction), geometry=geo)
    ent = model.transition.entries
    obs = noisy_copy(prof[7], np.random.default_rng(3))
    gears = [None, 1, -1] if direction == "mirrored" else [None]
    for gear in gears:
        emit = model.entry_emission(obs, gear)
        for a, b in [(0, ent.size), (0, ent.size // 2), (ent.size // 3, ent.size)]:
            np.testing.assert_array_equal(emit(a, b), model.emission_subset(obs, ent[a:b], gear))


@pytest.mark.parametrize("direction", list(DirectionModel))
@pytest.mark.parametrize("seed", [8, 13])
def test_wrong_odometry_pruned_against_exact(direction, seed):
    """Odometry pointing two alleys away, every direction model (mirrored: gear unknown): each
    pruned step is within its bound of the exact update of the same prior (turn steps too: the
    floor's entries evaluated in one call, the smallest dropped), a well-explained turn keeps
    fewer states than the entries, and the pruned filter ends where the exact one does."""
    from treeloc.hmm import filter_step

    rng = np.random.default_rng(seed)
    mp, starts, geo, prof, rows = orchard(4, n_lines=8)
    obs, states, turns, pass_id = route(geo, starts, prof, [6, 5, 4], rng)
    first, second = (int(x) + 1 for x in np.flatnonzero(np.diff(pass_id)))
    good = turns[first]
    turns[first] = Turn(good.forward_m, good.left_m + 2 * LINE_M, good.yaw_change_rad)
    exact, fast = (
        OnlineLocaliser(
            mp, starts, LIK, LocaliserConfig(direction=direction, prune_mass=p), geometry=geo
        )
        for p in (0.0, 1e-6)
    )
    m = fast.model
    n_entries = m.transition.entries.size
    ok = {0.0: [], 1e-6: []}
    for k in range(len(obs)):
        in_pass = k > 0 and turns[k] is None
        prev = fast.last
        r = fast.step(obs[k], None, turns[k], in_pass)
        band, jump = m.step_transition(turns[k], in_pass) if k else (m.transition, None)
        o = np.asarray(obs[k])
        same_prior = filter_step(
            prev,
            m.start,
            band,
            lambda s, o=o: m.emission(o) if s is None else m.emission_subset(o, s),
            t=k,
            jump=jump,
        )
        assert r.tv_bound <= 1e-6 * (1 + 1e-12)
        assert 0.5 * np.abs(r.posterior - same_prior.alpha).sum() <= r.tv_bound + 1e-12
        if k == second:  # a well-explained turn: not every entry becomes a state
            assert fast.last_support < n_entries
        ok[1e-6].append(r.best_tree == states[k])
        ok[0.0].append(exact.step(obs[k], None, turns[k], in_pass).best_tree == states[k])
    wrong = {p: np.flatnonzero(~np.array(v)).tolist() for p, v in ok.items()}
    print(f"{direction} seed={seed} turns {first}, {second}: wrong trees {wrong}")
    assert wrong[1e-6] == wrong[0.0]
    # recovered through the floor within 4 trees of the wrong turn; the next turn is right
    assert not [i for i in wrong[1e-6] if first + 4 <= i <= second + 3]
    assert 0.5 * np.abs(exact.alpha - fast.alpha).sum() < 1e-3


# --- in-row odometry (MapModel.advance_transition) ---------------------------------------------


def _spaced_row_map(spacing: np.ndarray, n_rows: int = 2):
    """``n_rows`` rows of identical trees along +x, 10 m apart, trunks spaced by ``spacing``."""
    x = np.concatenate([[0.0], np.cumsum(spacing)])
    n_pos = x.size
    xy = np.concatenate([np.column_stack([x, np.full(n_pos, 10.0 * r)]) for r in range(n_rows)])
    prof = typical_profiles(1, np.random.default_rng(0))[0]
    mp = Signatures.from_list([prof] * xy.shape[0])
    starts = np.arange(n_rows) * n_pos
    return mp, starts, MapGeometry(xy, np.zeros(n_rows)), prof, x


@pytest.mark.parametrize("direction", [DirectionModel.DIRECTED, DirectionModel.MIRRORED])
def test_advance_band_is_the_clamped_band_times_the_odometry_likelihood(direction):
    """Oracle: each source's row of the dense clamped band (unit vectors through the plain
    band kernel) times the likelihood of the advance given each move's map distance; the
    dense, sparse and scatter kernels and the backward one agree with it."""
    from treeloc.hmm import FilterStep, FilterWorkspace, _scatter_predict

    spacing = np.array([4.0, 6.0, 10.5, 5.0, 4.5, 6.5])
    mp, starts, geo, _prof, _x = _spaced_row_map(spacing)
    cfg = LocaliserConfig(direction=direction)
    model = MapModel(mp, starts, LIK, cfg, geometry=geo)
    band = model.pass_transition
    n, s = model.n_trees, model.n_states
    for advance in (0.3, 5.2, 10.0, 15.8):
        odo = model.advance_transition(advance)
        rows = []
        for src in range(s):
            e = np.zeros(s)
            e[src] = 1.0
            dense = band.predict(e)  # the clamped band's row of src
            tgt = np.arange(s) % n
            dist = np.hypot(*(geo.trunk_xy[tgt] - geo.trunk_xy[src % n]).T)
            fit = cfg.advance_floor + (1 - cfg.advance_floor) * np.exp(
                -0.5 * ((advance - dist) / cfg.advance_sigma_m) ** 2
            )
            want = dense * fit
            rows.append(want)
            np.testing.assert_allclose(odo.predict(e), want, atol=1e-12)
            np.testing.assert_allclose(odo.predict_sparse(e, np.array([src])), want, atol=1e-12)
            ws = FilterWorkspace(s)
            n_t, pending = _scatter_predict(
                FilterStep(np.array([1.0]), np.array([src]), 0.0, s), band, odo, ws
            )
            got = np.zeros(s)
            got[ws.touched[:n_t]] = ws.acc[ws.touched[:n_t]]
            ws.acc[ws.touched[:n_t]] = 0.0
            np.testing.assert_allclose(got, want, atol=1e-12)
            assert pending == 0.0
        a = np.array(rows)
        beta = np.random.default_rng(1).uniform(size=s)
        np.testing.assert_allclose(odo.backward(beta), a @ beta, atol=1e-12)


def _rows(op, s):
    """The dense rows A[i] of a transition operator (its predict of unit vectors)."""
    return [op.predict(np.eye(s)[i]) for i in range(s)]


def test_in_row_odometry_localises_a_row_of_identical_trees_by_its_spacing():
    """Identical signatures: only the trunk spacing (a gap of a missing tree, uneven planting)
    tells where the vehicle is. With the odometry between trunks the filter finds the tree;
    without it (or with the paper's transitions) it cannot."""
    rng = np.random.default_rng(3)
    spacing = rng.choice([4.0, 5.0, 6.5, 10.0], size=29)
    mp, starts, geo, prof, x = _spaced_row_map(spacing, n_rows=3)
    n_pos = x.size
    truth = np.arange(8, 20)  # a stretch of row 1 (states n_pos + i)
    obs = Signatures.from_list([prof] * truth.size)
    adv = np.concatenate([[np.nan], np.diff(x[truth]) + rng.normal(0, 0.2, truth.size - 1)])
    turns = [None] * truth.size
    cfg = LocaliserConfig(direction=DirectionModel.DIRECTED)
    with_odo = localise_online(mp, starts, obs, LIK, cfg, turns=turns, geometry=geo, advances=adv)
    without = localise_online(mp, starts, obs, LIK, cfg, turns=turns, geometry=geo)
    paper = LocaliserConfig(direction=DirectionModel.DIRECTED, transitions=Transitions.PAPER)
    ignored = localise_online(mp, starts, obs, LIK, paper, turns=turns, geometry=geo, advances=adv)
    # by the last trees the spacing pattern has singled out row 1's trees (rows 0 and 2 have
    # the same spacing, so only the position along the rows is known: sum over the rows)
    along = with_odo.tree[-4:] % n_pos
    np.testing.assert_array_equal(along, truth[-4:])
    assert without.probability[-1] < 0.2 and ignored.probability[-1] < 0.2
    off = localise_offline(mp, starts, obs, LIK, cfg, turns=turns, geometry=geo, advances=adv)
    np.testing.assert_array_equal(off.tree % n_pos, truth)


def test_tree_advances_are_the_along_pass_odometry():
    from treeloc.localise import tree_advances

    pass_id = np.array([5, 5, 5, 8, 8])
    yaw = np.deg2rad(30.0)
    s = np.array([0.0, 4.0, 9.5, 0.0, 3.0])
    x = np.cos(yaw) * s + 100.0
    y = np.sin(yaw) * s - 50.0
    x[3:], y[3:] = -x[3:], -y[3:]  # the second pass drives back (heading + pi)
    got = tree_advances(pass_id, x, y, {5: yaw, 8: yaw + np.pi})
    np.testing.assert_allclose(got, [np.nan, 4.0, 5.5, np.nan, 3.0], atol=1e-12)


def test_the_live_loop_of_the_readme_is_localise_trees_online(orchard):
    """OnlineLocaliser.from_map stepped with each tree's gear, turn and in-row advance (the
    README's live loop) gives the same matches as localise_trees online."""
    import treeloc as tl
    from treeloc.config import Mode, TreelocConfig

    tree_map = tl.read_map(orchard["gpkg"])
    query = tl.map_survey(tl.load_survey(orchard["repeat"]), TreelocConfig())
    gear_of = {p.row.row_id: p.row.gear for p in query.passes}
    turns, advances = tl.survey_turns(query), tl.survey_advances(query)
    assert np.isnan(advances[0]) and np.all(np.isnan(advances[[t is not None for t in turns]]))
    loc = tl.OnlineLocaliser.from_map(tree_map)
    live = []
    for k, sig in enumerate(query.trees.height_signature):
        gear = gear_of[int(query.trees.row_id[k])]
        in_pass = k > 0 and turns[k] is None
        live.append(loc.step(sig, gear, turns[k], in_pass, advance_m=advances[k]).best_tree)
    batch = tl.localise_trees(tree_map, query, mode=Mode.ONLINE)
    np.testing.assert_array_equal(live, batch.tree)


def twin_orchard(seed: int, n_lines: int = 6, n_pos: int = 24):
    """:func:`orchard` whose two sides of a line see the same trees: the side driven -x sees
    each tree's profile mirrored (scanned the other way), so with the gear unknown a pass along
    one side of a line and the other side driven in reverse gear fit the same observations."""
    mp, starts, geo, _prof, rows = orchard(seed, n_lines, n_pos)
    rng = np.random.default_rng(1000 + seed)
    base = typical_profiles(n_lines * n_pos, rng)
    prof = []
    for a, d in rows:
        line = a if d == 1 else a + 1
        order = np.arange(n_pos) if d == 1 else np.arange(n_pos)[::-1]
        prof += [base[line * n_pos + p] if d == 1 else base[line * n_pos + p][::-1] for p in order]
    mp = Signatures.from_list([noisy_copy(p, rng) for p in prof])
    return mp, starts, geo, prof, rows


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_turn_odometry_rules_out_the_reversed_other_side(seed):
    """Gear unknown, kidnapped start: along the first pass (line 1 from alley 1, +x) the other
    side of line 1 driven in reverse gear (alley 0, facing -x) explains every tree as well as
    the truth. The U-turn left into alley 2 (-x, line 3) tells them apart: from the reversed
    hypothesis the odometry points beyond the orchard's edge, where no tree is. That state must
    lose its mass at the turn; it used to keep all of it, spread over every row entry, and so
    reached the reversed other side of line 3, which then fitted every tree as well."""
    rng = np.random.default_rng(200 + seed)
    mp, starts, geo, prof, rows = twin_orchard(seed)
    obs, states, turns, pass_id = route(geo, starts, prof, [2, 5], rng)
    t = int(np.flatnonzero(np.diff(pass_id))[0]) + 1
    loc = OnlineLocaliser(mp, starts, LIK, LocaliserConfig(direction="mirrored"), geometry=geo)
    n = loc.model.n_trees
    bounds = np.append(starts, n)
    # the second pass's twin: the other side of line 3 (alley 3, +x) driven in reverse gear
    twin = n + np.arange(bounds[6], bounds[7])
    truth_row = np.arange(bounds[5], bounds[6])
    p_row, p_twin = [], []
    for k in range(len(obs)):
        r = loc.step(obs[k], None, turns[k], in_pass=k > 0)
        p_row.append(r.posterior[truth_row].sum())
        p_twin.append(r.posterior[twin].sum())
        if k == t - 1:  # the other side of line 1 in reverse gear, at the end of the first pass
            p_twin_before = r.posterior[n + np.arange(bounds[1], bounds[2])].sum()
        assert k < t + 2 or r.best_tree == states[k]
    p_row, p_twin = np.array(p_row[t:]), np.array(p_twin[t:])
    print(
        f"seed={seed}: twin before the turn {p_twin_before:.3f}; after it: forward on the "
        f"truth's row {p_row.round(3)}, the reversed other side {p_twin[:4]}"
    )
    # after the turn the filter is on the truth's row, driving forward, and the other side in
    # reverse gear (which fits each tree as well from then on) starts from nothing
    assert p_row[2:].min() > 0.95
    assert p_twin[:4].max() < 1e-3
