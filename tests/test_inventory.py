"""treeloc update / history end to end on simulated days: a removed tree is reported missing, a
replant new (and matched by the next survey), history recorded, ids kept, the map replaced
atomically; the query-to-map fit along a drifting pass."""

from __future__ import annotations

import csv
import shutil
import sqlite3
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from treeloc.alignment import fit_along_track, fit_similarity
from treeloc.cli import app
from treeloc.errors import InputError
from treeloc.io import mapfile
from treeloc.io.mapfile import read_history, read_map

MATCH_RADIUS_M = 1.2


def _csv(path: Path) -> list[dict[str, str]]:
    with path.open() as fh:
        return list(csv.DictReader(fh))


def _xy(rows: list[dict[str, str]]) -> np.ndarray:
    return np.array([[float(r["x"]), float(r["y"])] for r in rows]).reshape(-1, 2)


@pytest.fixture(scope="session")
def days(orchard: dict[str, Path], tmp_path_factory: pytest.TempPathFactory) -> dict[str, object]:
    """The conftest orchard's map, then two later days of its repeat survey: on both, one tree
    of the surveyed line is gone and a small tree stands in one of its gaps."""
    from treeloc.experiments.inventory import _schedule, simulate_with_changes
    from treeloc.simulate import Scenario
    from treeloc.simulate.config import default_orchard_config
    from treeloc.simulate.orchard import build_orchard

    root = tmp_path_factory.mktemp("days")
    orch = build_orchard(3, default_orchard_config(Scenario.MAP, True), guarantee_kinds=True)
    t = orch.trees
    _, plan = _schedule(
        t.line.astype(np.int64),
        t.index.astype(np.int64),
        t.kind.astype(np.int64),
        1,
        1,
        1,
        np.random.default_rng(7),
        separation=2,
    )
    removed, planted = plan[0]
    surveys = {
        day: simulate_with_changes(
            root / f"day{day}",
            "repeat",
            3,
            10 + day,
            True,
            removed=removed,
            planted=planted,
            rate_hz=15.0,
        )
        for day in (1, 2)
    }
    gpkg = root / "map.gpkg"
    shutil.copyfile(orchard["gpkg"], gpkg)
    before = read_map(gpkg)
    snapshots = {0: gpkg.read_bytes()}
    runner = CliRunner()
    out = {}
    for day in (1, 2):
        ch = root / f"changes{day}.csv"
        res = runner.invoke(app, ["update", str(gpkg), str(surveys[day]), "--changes", str(ch)])
        assert res.exit_code == 0, res.output
        out[day] = _csv(ch)
        snapshots[day] = gpkg.read_bytes()
    truth = np.genfromtxt(
        orchard["map"] / "truth" / "trees.csv", delimiter=",", names=True, dtype=None, encoding=None
    )
    txy = np.column_stack([truth["x"], truth["y"]]).astype(np.float64)
    return {
        "root": root,
        "gpkg": gpkg,
        "surveys": surveys,
        "changes": out,
        "before": before,
        "txy": txy,
        "removed": removed,
        "planted": planted,
        "snapshots": snapshots,
    }


def test_the_removed_tree_is_missing_and_the_replant_new(days: dict) -> None:
    ch = days["changes"][1]
    missing = [r for r in ch if r["status"] == "missing"]
    new = [r for r in ch if r["status"] == "new"]
    txy = days["txy"]
    assert len(missing) == len(days["removed"]) == 1
    assert len(new) == len(days["planted"]) == 1
    assert np.hypot(*(_xy(missing)[0] - txy[days["removed"][0]])) <= MATCH_RADIUS_M
    assert np.hypot(*(_xy(new)[0] - txy[days["planted"][0]])) <= MATCH_RADIUS_M
    assert all(0.5 <= float(r["probability"]) <= 1.0 for r in ch)
    before = days["before"]
    assert int(missing[0]["plant_id"]) in set(before.plants.plant_id.tolist())
    assert int(new[0]["plant_id"]) > int(before.plants.plant_id.max())


def test_the_next_survey_reports_nothing_again_and_sees_the_new_tree(days: dict) -> None:
    assert days["changes"][2] == []  # changes against the map before the update only
    new_id = int(next(r for r in days["changes"][1] if r["status"] == "new")["plant_id"])
    h = read_history(days["gpkg"], new_id)
    assert set(h.survey_id.tolist()) == {1, 2}  # found new on day 1, matched on day 2
    gone = int(next(r for r in days["changes"][1] if r["status"] == "missing")["plant_id"])
    assert set(read_history(days["gpkg"], gone).survey_id.tolist()) == {0}


def test_the_map_after_updates(days: dict) -> None:
    before, after = days["before"], read_map(days["gpkg"])
    mapfile_validate(days["gpkg"])
    # ids are never reused or renumbered: every old tree and plant keeps its id and attributes
    b, a = before.trees, after.trees
    pos = {int(t): k for k, t in enumerate(a.tree_id.tolist())}
    k = np.array([pos[int(t)] for t in b.tree_id.tolist()])
    for c in ("row_id", "x", "y", "width", "height", "plant_id", "s_m"):
        assert np.array_equal(b.column(c), a.column(c)[k]), c
    assert np.allclose(
        b.height_signature.values, np.concatenate([a.height_signature[i] for i in k])
    )
    assert set(after.plants.plant_id.tolist()) >= set(before.plants.plant_id.tolist())
    new_id = int(next(r for r in days["changes"][1] if r["status"] == "new")["plant_id"])
    gone = int(next(r for r in days["changes"][1] if r["status"] == "missing")["plant_id"])
    status = dict(zip(after.plants.plant_id.tolist(), after.plants.status.tolist(), strict=True))
    assert status[gone] == "missing" and status[new_id] == "present"
    assert sum(s == "missing" for s in status.values()) == 1
    # the new plant has per-side trees with signatures, in order in the passes they were seen along
    new_trees = np.flatnonzero(a.plant_id == new_id)
    assert (
        1 <= new_trees.size <= 2
        and int(after.plants.n_sides[after.plants.index_of(np.array([new_id]))][0])
        == new_trees.size
    )
    assert set(a.tree_id[new_trees].tolist()).isdisjoint(b.tree_id.tolist())
    for i in new_trees:
        row = a.row_id[i]
        sel = np.flatnonzero(a.row_id == row)
        assert np.array_equal(
            a.index[sel], np.arange(sel.size)
        )  # localisation order = (row, index)
        s = a.s_m[sel]
        assert np.all(np.diff(s) > 0) or np.all(np.diff(s) < 0)
        assert a.height_signature[i].size == a.slice_stop[i] - a.slice_start[i] > 0
        assert after.rows.n_trees[np.searchsorted(after.rows.row_id, row)] == sel.size
    # the history: survey 0 is the map, then each update
    assert after.surveys.survey_id.tolist() == [0, 1, 2]
    assert after.surveys.kind.tolist() == ["map", "update", "update"]
    h = after.history
    assert h is not None
    for sid in (1, 2):
        n_obs = int(after.surveys.n_observed[sid])
        assert np.sum(h.survey_id == sid) >= 0.95 * n_obs  # target: >= 95% of a survey's trees
        assert after.surveys.fingerprint[sid] not in ("", after.surveys.fingerprint[0])
    assert np.all((h.probability > 0) & (h.probability <= 1))


def mapfile_validate(path: Path) -> None:
    from tests.test_mapfile import validate

    validate(path)


def test_a_survey_recorded_twice_is_refused_unless_forced(days: dict, tmp_path: Path) -> None:
    gpkg = tmp_path / "m.gpkg"
    gpkg.write_bytes(days["snapshots"][2])
    res = CliRunner().invoke(app, ["update", str(gpkg), str(days["surveys"][1])])
    assert res.exit_code == 2 and "already recorded" in res.output and "survey 1" in res.output
    assert gpkg.read_bytes() == days["snapshots"][2]
    res = CliRunner().invoke(
        app,
        [
            "update",
            str(gpkg),
            str(days["surveys"][1]),
            "--force",
            "--changes",
            str(tmp_path / "c.csv"),
        ],
    )
    assert res.exit_code == 0, res.output
    m = read_map(gpkg)
    assert m.surveys.survey_id.tolist() == [0, 1, 2, 3] and bool(m.surveys.forced[3])
    assert _csv(tmp_path / "c.csv") == []


def test_a_failed_update_leaves_the_previous_map(
    days: dict, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    gpkg = tmp_path / "m.gpkg"
    gpkg.write_bytes(days["snapshots"][0])
    real = mapfile._apply

    def half(conn, u, survey, srs_id):  # type: ignore[no-untyped-def]
        real(conn, u, survey, srs_id)  # everything written to the copy ...
        raise KeyboardInterrupt  # ... then killed before the rename

    monkeypatch.setattr(mapfile, "_apply", half)
    with pytest.raises(KeyboardInterrupt):
        from treeloc.app import run_update

        run_update(gpkg, days["surveys"][1], tmp_path / "c.csv")
    assert gpkg.read_bytes() == days["snapshots"][0]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.gpkg"]


def test_history_and_plants_from_the_command_line(days: dict, tmp_path: Path) -> None:
    runner = CliRunner()
    gpkg = days["gpkg"]
    out = tmp_path / "h.csv"
    assert runner.invoke(app, ["history", str(gpkg), "-o", str(out)]).exit_code == 0
    rows = _csv(out)
    assert list(rows[0])[:7] == [
        "plant_id",
        "survey_id",
        "time",
        "height",
        "width",
        "volume",
        "probability",
    ]
    assert "tree_id" in rows[0]
    pid = rows[-1]["plant_id"]
    one = tmp_path / "one.csv"
    assert runner.invoke(app, ["history", str(gpkg), "-o", str(one), "--plant", pid]).exit_code == 0
    assert {r["plant_id"] for r in _csv(one)} == {pid} and len(_csv(one)) == sum(
        r["plant_id"] == pid for r in rows
    )
    res = runner.invoke(app, ["history", str(gpkg), "-o", str(one), "--plant", pid])
    assert res.exit_code == 2 and "already exists" in res.output
    plants = tmp_path / "p.csv"
    trees = tmp_path / "t.csv"
    assert (
        runner.invoke(
            app, ["export", str(gpkg), "--plants", str(plants), "--trees", str(trees)]
        ).exit_code
        == 0
    )
    p, t = _csv(plants), _csv(trees)
    assert list(p[0])[:8] == [
        "plant_id",
        "x",
        "y",
        "height",
        "width",
        "volume",
        "n_sides",
        "status",
    ]
    assert {r["status"] for r in p} == {"present", "missing"}
    assert {r["plant_id"] for r in t} <= {r["plant_id"] for r in p}
    sides = {}
    for r in t:
        sides.setdefault(r["plant_id"], set()).add(r["row_id"])
    assert all(int(r["n_sides"]) <= len(sides[r["plant_id"]]) for r in p)
    matches = tmp_path / "m.csv"
    res = runner.invoke(
        app, ["localise", str(days["surveys"][2]), "-m", str(gpkg), "-o", str(matches), "--quiet"]
    )
    assert res.exit_code == 0, res.output
    plant_of = {r["tree_id"]: r["plant_id"] for r in t}
    assert all(plant_of[r["tree_id"]] == r["plant_id"] for r in _csv(matches))


def test_a_format1_map_is_updated_to_format2(
    days: dict, orchard: dict[str, Path], tmp_path: Path
) -> None:
    from tests.test_mapfile import _write_format1

    old = tmp_path / "old.gpkg"
    _write_format1(old, read_map(orchard["gpkg"]))
    res = CliRunner().invoke(
        app, ["update", str(old), str(days["surveys"][1]), "--changes", str(tmp_path / "c.csv")]
    )
    assert res.exit_code == 0, res.output
    mapfile_validate(old)
    with sqlite3.connect(old) as c:
        assert c.execute("SELECT count(*) FROM side_trees").fetchone()[0] > 0
    assert [r["status"] for r in _csv(tmp_path / "c.csv")] == [
        r["status"] for r in days["changes"][1]
    ]
    with pytest.raises(InputError, match="already recorded"):
        from treeloc.app import run_update

        run_update(old, days["surveys"][1])


def test_fit_along_track_follows_a_drifting_frame() -> None:
    rng = np.random.default_rng(0)
    print("seed 0")
    s = np.sort(rng.uniform(0, 300, 60))
    q = np.column_stack([s, rng.normal(0, 0.05, s.size)])
    # the odometry frame turns and slides as the vehicle drives: map = R(a(s)) q + t(s)
    ang = 0.3 + 4e-4 * s
    shift = np.column_stack([100 + 0.01 * s, 50 - 0.006 * s])
    m = (
        np.einsum(
            "nij,nj->ni",
            np.array([[[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]] for a in ang]),
            q,
        )
        + shift
    )
    m_obs = m + rng.normal(0, 0.05, m.shape)
    m_obs[7] += [3.0, -2.0]  # a wrong match
    local = fit_along_track(q, m_obs, s, window_m=25.0)
    err_local = np.hypot(*(local.apply(q, s) - m).T)
    err_global = np.hypot(*(fit_similarity(q, m_obs).apply(q) - m).T)
    print("median error local", np.median(err_local), "global", np.median(err_global))
    assert np.median(err_local) < 0.2 and np.median(err_local) < 0.2 * np.median(err_global)
    back = local.inverse_apply(local.apply(q, s), s)
    assert np.allclose(back, q, atol=1e-2)
