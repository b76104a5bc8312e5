"""End to end on a small simulated orchard, through the files and the CLI a user would use."""

from __future__ import annotations

import csv
import sqlite3
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from treeloc.cli import app
from treeloc.errors import OutputExistsError
from treeloc.experiments.demo import map_truth, score_matches
from treeloc.io.export import MATCHES_COLUMNS, ROWS_COLUMNS, TREES_COLUMNS
from treeloc.io.mapfile import read_map

runner = CliRunner()


def _csv(path: Path) -> list[dict[str, str]]:
    with path.open() as fh:
        return list(csv.DictReader(fh))


def test_map_is_a_geopackage_a_gis_reader_opens(orchard: dict[str, Path]) -> None:
    import pyogrio

    layers = dict(pyogrio.list_layers(orchard["gpkg"]).tolist())
    assert layers["trees"] == "Point" and layers["rows"] == "LineString"
    meta, _, geom, fields = pyogrio.raw.read(orchard["gpkg"], layer="trees")
    names = list(meta["fields"])
    import shapely

    pts = shapely.from_wkb(geom)
    x = fields[names.index("x")]
    assert np.allclose(shapely.get_x(pts), x)
    assert np.all(x > 1e5)  # geo-referenced survey frame, full coordinates
    truth = map_truth(orchard["gpkg"], orchard["map"])
    assert (truth.tree_id >= 0).mean() > 0.9  # trunk estimates land on truth trunks
    with sqlite3.connect(orchard["gpkg"]) as conn:
        kinds = dict(conn.execute("SELECT table_name, data_type FROM gpkg_contents").fetchall())
    assert kinds["signatures"] == "attributes" and kinds["metadata"] == "attributes"
    m = read_map(orchard["gpkg"])
    assert m.provenance["treeloc_version"] and len(m.provenance["inputs"]) == 2
    assert len(m.height_signature) == m.n_trees


def test_export_has_contract_columns(orchard: dict[str, Path], tmp_path: Path) -> None:
    res = runner.invoke(
        app,
        [
            "export",
            str(orchard["gpkg"]),
            "--trees",
            str(tmp_path / "t.csv"),
            "--rows",
            str(tmp_path / "r.csv"),
        ],
    )
    assert res.exit_code == 0, res.output
    trees, rows = _csv(tmp_path / "t.csv"), _csv(tmp_path / "r.csv")
    assert tuple(trees[0].keys())[: len(TREES_COLUMNS)] == TREES_COLUMNS
    assert tuple(rows[0].keys())[: len(ROWS_COLUMNS)] == ROWS_COLUMNS
    assert sum(int(r["n_trees"]) for r in rows) == len(trees)
    # full float64 precision: more than 6 significant digits after the UTM-sized integer part
    assert len(trees[0]["x"].split(".")[1]) >= 6


@pytest.mark.parametrize("mode", ["offline", "online"])
def test_localise_repeat_survey(orchard: dict[str, Path], mode: str, tmp_path: Path) -> None:
    out = tmp_path / "m.csv"
    res = runner.invoke(
        app,
        [
            "localise",
            str(orchard["repeat"]),
            "-m",
            str(orchard["gpkg"]),
            "-o",
            str(out),
            "--mode",
            mode,
            "--quiet",
        ],
    )
    assert res.exit_code == 0, res.output
    rows = _csv(out)
    assert tuple(rows[0].keys())[: len(MATCHES_COLUMNS)] == MATCHES_COLUMNS
    times = [float(r["time"]) for r in rows]
    assert all(0 <= float(r["probability"]) <= 1 for r in rows)
    assert times == sorted(times)  # observation order
    ratio, n = score_matches(out, orchard["repeat"], map_truth(orchard["gpkg"], orchard["map"]))
    assert n >= 10
    assert ratio >= (0.8 if mode == "offline" else 0.6), ratio  # chance is ~2%


def test_reverse_pass_localised_with_mirrored_model(
    orchard: dict[str, Path], tmp_path: Path
) -> None:
    mkeys = map_truth(orchard["gpkg"], orchard["map"])
    ratios = {}
    for model, direction in (("mirrored", "known"), ("paper", "unknown")):
        out = tmp_path / f"{model}.csv"
        res = runner.invoke(
            app,
            [
                "localise",
                str(orchard["reverse"]),
                "-m",
                str(orchard["gpkg"]),
                "-o",
                str(out),
                "--model",
                model,
                "--direction",
                direction,
                "--quiet",
            ],
        )
        assert res.exit_code == 0, res.output
        ratios[model] = score_matches(out, orchard["reverse"], mkeys)[0]
    assert ratios["mirrored"] >= 0.9
    assert ratios["mirrored"] > ratios["paper"]


def test_refuses_to_overwrite_and_errors_are_one_line(
    orchard: dict[str, Path], tmp_path: Path
) -> None:
    res = runner.invoke(app, ["map", str(orchard["map"]), "-o", str(orchard["gpkg"]), "--quiet"])
    assert res.exit_code == 2
    assert "already exists" in res.output and "--overwrite" in res.output
    res = runner.invoke(app, ["map", str(tmp_path / "nothing"), "-o", str(tmp_path / "x.gpkg")])
    assert res.exit_code == 2 and len(res.output.strip().splitlines()) == 1
    assert not (tmp_path / "x.gpkg").exists()
    bad = tmp_path / "bad.gpkg"
    bad.write_text("not a map")
    res = runner.invoke(app, ["export", str(bad), "--trees", str(tmp_path / "t.csv")])
    assert res.exit_code == 2 and str(bad) in res.output
    assert not (tmp_path / "t.csv").exists()


def test_failure_mid_write_leaves_no_map(
    orchard: dict[str, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from treeloc.io import mapfile

    m = read_map(orchard["gpkg"])
    target = tmp_path / "half.gpkg"

    def boom(*_a: object, **_k: object) -> None:
        raise RuntimeError("disk full")

    monkeypatch.setattr(mapfile, "_register_attributes", boom)
    with pytest.raises(RuntimeError):
        mapfile.write_map(target, m)
    assert list(tmp_path.iterdir()) == []
    monkeypatch.undo()
    mapfile.write_map(target, m)
    with pytest.raises(OutputExistsError):
        mapfile.write_map(target, m)
    back = read_map(target)
    assert np.array_equal(back.trees.tree_id, m.trees.tree_id)
    assert np.array_equal(back.trees.x, m.trees.x) and back.config == m.config
    assert np.allclose(back.height_signature.values, m.height_signature.values)


def test_help_is_fast_and_lists_commands() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "treeloc", "--help"], capture_output=True, text=True, check=True
    )
    for cmd in ("simulate", "map", "export", "localise", "calibrate", "experiment", "demo"):
        assert cmd in out.stdout
    mods = subprocess.run(
        [sys.executable, "-c", "import treeloc.cli, sys; print(' '.join(sys.modules))"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.split()
    assert "numba" not in mods and "laspy" not in mods


def test_calibrate_updates_the_map_likelihood(orchard: dict[str, Path], tmp_path: Path) -> None:
    import shutil

    target = tmp_path / "cal.gpkg"
    shutil.copyfile(orchard["gpkg"], target)
    before = read_map(target).likelihood
    res = runner.invoke(app, ["calibrate", str(target), str(orchard["repeat"]), "--quiet"])
    assert res.exit_code == 0, res.output
    after = read_map(target)
    assert after.provenance["likelihood_source"].startswith("self-calibrated")
    assert not np.array_equal(after.likelihood.d, before.d)
    assert np.all(np.diff(after.likelihood.value) <= 0)  # L(d) = P(D_same > d) never rises
    out = tmp_path / "m.csv"
    assert (
        runner.invoke(
            app, ["localise", str(orchard["repeat"]), "-m", str(target), "-o", str(out), "--quiet"]
        ).exit_code
        == 0
    )
    assert score_matches(out, orchard["repeat"], map_truth(target, orchard["map"]))[0] >= 0.8


def test_a_wrong_start_row_does_not_lock_the_online_filter_out(
    orchard: dict[str, Path], tmp_path: Path
) -> None:
    """In-pass steps never leave a row: a start row given with full trust and wrong holds the
    filter in the wrong row for the whole (single-pass) reverse survey; the default trust
    (``localisation.start_row_trust``) spreads the rest of the prior over every tree."""
    mkeys = map_truth(orchard["gpkg"], orchard["map"])
    with sqlite3.connect(orchard["gpkg"]) as con:
        rows = [r for (r,) in con.execute("SELECT row_id FROM rows ORDER BY row_id")]

    def ratio(start_row: int, *extra: str) -> float:
        out = tmp_path / f"m{start_row}{len(extra)}.csv"
        argv = ["localise", str(orchard["reverse"]), "-m", str(orchard["gpkg"]), "-o", str(out)]
        argv += ["--mode", "online", "--start-row", str(start_row), "--quiet", *extra]
        res = runner.invoke(app, argv)
        assert res.exit_code == 0, res.output
        return score_matches(out, orchard["reverse"], mkeys)[0]

    default = {r: ratio(r) for r in rows}
    right = max(default, key=default.__getitem__)
    assert default[right] >= 0.9, default
    assert all(v >= 0.5 for v in default.values()), default  # wrong rows recover within the pass
    wrong = next(r for r in rows if r != right)
    assert ratio(wrong, "--set", "localisation.start_row_trust=1") < 0.2
