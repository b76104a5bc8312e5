"""The map GeoPackage: GDAL's validator accepts it, OGR sees every layer with its keys, a round
trip keeps everything, format 1 maps still read, and every bad map is one line naming it."""

from __future__ import annotations

import importlib.util
import json
import shutil
import sqlite3
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from treeloc.cli import app
from treeloc.errors import InputError
from treeloc.io.mapfile import read_history, read_map, write_map
from treeloc.plants import PLANT_COLUMNS
from treeloc.treemap import HISTORY_COLUMNS, ROW_COLUMNS, SURVEY_COLUMNS, TREE_COLUMNS, TreeMap


def _validator() -> Path:
    spec = importlib.util.find_spec("osgeo_utils")
    assert spec is not None and spec.submodule_search_locations, "pip install --no-deps gdal-utils"
    return Path(list(spec.submodule_search_locations)[0]) / "samples" / "validate_gpkg.py"


def validate(path: Path) -> None:
    """GDAL's GeoPackage validator, as a script (vector checks need no GDAL bindings)."""
    res = subprocess.run(
        [sys.executable, str(_validator()), "--extra", "--warning-as-error", str(path)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 0, res.stdout + res.stderr


def test_the_map_passes_gdals_validator(orchard: dict[str, Path]) -> None:
    validate(orchard["gpkg"])


def test_the_validator_catches_what_it_should(orchard: dict[str, Path], tmp_path: Path) -> None:
    # the check is real: a TEXT primary key (today's main had one) is rejected
    bad = tmp_path / "bad.gpkg"
    shutil.copyfile(orchard["gpkg"], bad)
    with sqlite3.connect(bad) as c:
        c.execute("CREATE TABLE extra (name TEXT PRIMARY KEY, value TEXT)")
        c.execute(
            "INSERT INTO gpkg_contents (table_name, data_type, identifier) VALUES ('extra', "
            "'attributes', 'extra')"
        )
    res = subprocess.run(
        [sys.executable, str(_validator()), str(bad)], capture_output=True, text=True, timeout=120
    )
    assert res.returncode != 0 and "119" in res.stdout + res.stderr


def test_layout(orchard: dict[str, Path]) -> None:
    with sqlite3.connect(orchard["gpkg"]) as c:
        contents = dict(c.execute("SELECT table_name, data_type FROM gpkg_contents").fetchall())
        assert {k: contents[k] for k in ("trees", "side_trees", "rows", "lines")} == dict.fromkeys(
            ("trees", "side_trees", "rows", "lines"), "features"
        )
        for t in (
            "signatures",
            "row_slices",
            "match_likelihood",
            "metadata",
            "surveys",
            "history",
            "plant_history",
            "plant_latest",
        ):
            assert contents[t] == "attributes"
        # no made-up SRS without a CRS: the undefined Cartesian one
        assert {r[0] for r in c.execute("SELECT srs_id FROM gpkg_geometry_columns")} == {-1}
        assert (
            c.execute("SELECT count(*) FROM gpkg_spatial_ref_sys WHERE srs_id = 99999").fetchone()[
                0
            ]
            == 0
        )
        for table in (
            "trees",
            "side_trees",
            "rows",
            "lines",
            "signatures",
            "row_slices",
            "match_likelihood",
            "metadata",
            "surveys",
            "history",
        ):
            info = c.execute(f'PRAGMA table_info("{table}")').fetchall()
            names = [r[1] for r in info]
            assert "index" not in names
            pk = [r for r in info if r[5]]
            assert [(r[1], r[2]) for r in pk] == [("fid", "INTEGER")], table
        types = {r[1]: r[2] for r in c.execute('PRAGMA table_info("side_trees")')}
        assert types["small"] == "BOOLEAN" and types["row_index"] == "INTEGER"
        # keys are UNIQUE columns beside the fid
        uniq = {
            (t, c.execute(f'PRAGMA index_info("{i[1]}")').fetchone()[2])
            for t in (
                "trees",
                "side_trees",
                "signatures",
                "row_slices",
                "surveys",
                "match_likelihood",
                "metadata",
            )
            for i in c.execute(f'PRAGMA index_list("{t}")').fetchall()
            if i[2]
        }
        for want in (
            ("trees", "plant_id"),
            ("side_trees", "tree_id"),
            ("signatures", "tree_id"),
            ("row_slices", "row_id"),
            ("surveys", "survey_id"),
            ("match_likelihood", "name"),
            ("metadata", "key"),
        ):
            assert want in uniq
        # provenance where GIS tools look
        md = " ".join(r[0] for r in c.execute("SELECT metadata FROM gpkg_metadata"))
        assert "treeloc_provenance" in md and "treeloc_version" in md
        plan = " ".join(
            str(r) for r in c.execute("EXPLAIN QUERY PLAN SELECT * FROM history WHERE plant_id = 3")
        )
        assert "history_plant_id" in plan
        assert c.execute("PRAGMA foreign_key_check").fetchall() == []
        # survey 0 is the mapping survey: one history row per per-side tree
        n_side = c.execute("SELECT count(*) FROM side_trees").fetchone()[0]
        assert c.execute("SELECT count(*) FROM history WHERE survey_id = 0").fetchone()[0] == n_side
        assert c.execute("SELECT kind FROM surveys WHERE survey_id = 0").fetchone()[0] == "map"


def test_ogr_reads_every_layer_with_its_keys(orchard: dict[str, Path]) -> None:
    import pyogrio
    import pyogrio.raw

    layers = {name for name, _ in pyogrio.list_layers(orchard["gpkg"])}
    assert {
        "trees",
        "side_trees",
        "rows",
        "lines",
        "signatures",
        "history",
        "plant_history",
        "plant_latest",
    } <= layers
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for layer, key in (
            ("trees", "plant_id"),
            ("side_trees", "tree_id"),
            ("signatures", "tree_id"),
            ("row_slices", "row_id"),
            ("history", "plant_id"),
            ("plant_history", "plant_id"),
            ("plant_latest", "plant_id"),
        ):
            meta, _idx, _geom, fields = pyogrio.raw.read(orchard["gpkg"], layer=layer)
            assert key in list(meta["fields"]), layer
        m = read_map(orchard["gpkg"])
        meta, _, _, fields = pyogrio.raw.read(orchard["gpkg"], layer="plant_latest")
        assert len(fields[0]) == len(m.plants)  # one row per plant: a one-to-one join


def _same(a: TreeMap, b: TreeMap) -> None:
    for c in PLANT_COLUMNS:
        assert np.array_equal(a.plants.column(c), b.plants.column(c)), c
    for c in (*TREE_COLUMNS, "plant_id"):
        assert np.array_equal(a.trees.column(c), b.trees.column(c)), c
    for c in (*ROW_COLUMNS, "line_id", "line_side"):
        assert np.allclose(a.rows.column(c), b.rows.column(c)), c
    assert a.history is not None and b.history is not None
    for c in HISTORY_COLUMNS:
        assert np.array_equal(a.history.column(c), b.history.column(c)), c
    for c in SURVEY_COLUMNS:
        assert np.array_equal(a.surveys.column(c), b.surveys.column(c)), c
    assert np.allclose(a.trees.height_signature.values, b.trees.height_signature.values, atol=1e-5)


def test_round_trip_keeps_everything(orchard: dict[str, Path], tmp_path: Path) -> None:
    m = read_map(orchard["gpkg"])
    target = tmp_path / "copy.gpkg"
    write_map(target, m)
    _same(m, read_map(target))
    crs = tmp_path / "crs.gpkg"
    write_map(crs, TreeMap(**{**m.__dict__, "crs": "EPSG:32754"}))
    validate(crs)
    with sqlite3.connect(crs) as c:
        assert {r[0] for r in c.execute("SELECT srs_id FROM gpkg_geometry_columns")} == {32754}
    assert read_map(crs).crs == "EPSG:32754"
    assert read_map(target, history=False).history is None
    with pytest.raises(ValueError, match="history"):
        write_map(tmp_path / "x.gpkg", read_map(target, history=False))


def test_history_of_one_plant(orchard: dict[str, Path]) -> None:
    m = read_map(orchard["gpkg"])
    pid = int(m.plants.plant_id[np.argmax(m.plants.n_sides)])
    h = read_history(orchard["gpkg"], pid)
    sel = m.trees.plant_id == pid
    assert set(h.tree_id.tolist()) == set(m.trees.tree_id[sel].tolist()) and len(h) == int(
        sel.sum()
    )
    assert np.all(h.survey_id == 0) and np.all(h.probability == 1.0)
    with pytest.raises(InputError, match="no plant 999999"):
        read_history(orchard["gpkg"], 999999)


def _write_format1(path: Path, m: TreeMap) -> None:
    """A map as treeloc 0.2 wrote it before plants (per-side trees in ``trees``, TEXT keys)."""
    import pyogrio.raw
    import shapely

    t, r = m.trees, m.rows
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        pyogrio.raw.write(
            str(path),
            np.asarray(shapely.to_wkb(shapely.points(t.x, t.y)), dtype=object),
            [t.column(f).astype(np.int32) if f == "small" else t.column(f) for f in TREE_COLUMNS],
            list(TREE_COLUMNS),
            layer="trees",
            driver="GPKG",
            geometry_type="Point",
        )
        pyogrio.raw.write(
            str(path),
            np.asarray(shapely.to_wkb([shapely.linestrings(p) for p in r.paths]), dtype=object),
            [r.column(f) for f in ROW_COLUMNS],
            list(ROW_COLUMNS),
            layer="rows",
            driver="GPKG",
            geometry_type="LineString",
            append=True,
        )
    with sqlite3.connect(path) as c:
        c.execute(
            "CREATE TABLE signatures (tree_id INTEGER PRIMARY KEY, n_slices INTEGER, height BLOB, "
            "volume BLOB)"
        )
        c.executemany(
            "INSERT INTO signatures VALUES (?, ?, ?, ?)",
            [
                (int(i), len(h), np.asarray(h, "<f4").tobytes(), np.asarray(v, "<f4").tobytes())
                for i, h, v in zip(t.tree_id, t.height_signature, t.volume_signature, strict=True)
            ],
        )
        c.execute(
            "CREATE TABLE row_slices (row_id INTEGER PRIMARY KEY, s0_m REAL, slice_width_m REAL, "
            "n_slices INTEGER, height BLOB, volume BLOB)"
        )
        c.executemany(
            "INSERT INTO row_slices VALUES (?, ?, ?, ?, ?, ?)",
            [
                (
                    k,
                    d.s0_m,
                    d.slice_width_m,
                    len(d.height),
                    np.asarray(d.height, "<f4").tobytes(),
                    np.asarray(d.volume, "<f4").tobytes(),
                )
                for k, d in r.slices.items()
            ],
        )
        c.execute("CREATE TABLE match_likelihood (name TEXT PRIMARY KEY, value TEXT)")
        c.executemany(
            "INSERT INTO match_likelihood VALUES (?, ?)",
            [
                (k, json.dumps(np.asarray(v).tolist() if isinstance(v, np.ndarray) else v))
                for k, v in m.likelihood.to_table().items()
            ],
        )
        c.execute("CREATE TABLE metadata (key TEXT PRIMARY KEY, value TEXT)")
        meta = {**dict(m.provenance), "config": m.config.model_dump(mode="json"), "crs": m.crs}
        c.executemany(
            "INSERT INTO metadata VALUES (?, ?)", [(k, json.dumps(v)) for k, v in meta.items()]
        )
        for name in ("signatures", "row_slices", "match_likelihood", "metadata"):
            c.execute(
                "INSERT INTO gpkg_contents (table_name, data_type, identifier) VALUES (?, "
                "'attributes', ?)",
                (name, name),
            )


def test_a_format1_map_still_reads_with_its_plants(
    orchard: dict[str, Path], tmp_path: Path
) -> None:
    m = read_map(orchard["gpkg"])
    old = tmp_path / "old.gpkg"
    _write_format1(old, m)
    back = read_map(old)
    assert np.array_equal(back.trees.tree_id, m.trees.tree_id)
    assert np.array_equal(back.trees.plant_id, m.trees.plant_id)  # the same association
    assert np.array_equal(back.plants.plant_id, m.plants.plant_id)
    assert back.history is not None and len(back.history) == len(m.trees)
    assert back.surveys.fingerprint[0] == m.surveys.fingerprint[0]
    h = read_history(old, int(m.plants.plant_id[0]))
    assert len(h) == int(np.sum(m.trees.plant_id == m.plants.plant_id[0]))
    out = tmp_path / "plants.csv"
    res = CliRunner().invoke(app, ["export", str(old), "--plants", str(out)])
    assert res.exit_code == 0, res.output
    assert (
        out.read_text()
        .splitlines()[0]
        .startswith("plant_id,x,y,height,width,volume,n_sides,status")
    )


def _corrupt(kind: str, src: Path, dst: Path) -> str:
    """Make a bad map of one kind; returns a piece of the expected message."""
    if kind == "garbage":
        dst.write_bytes(b"definitely not a database" * 40)
        return "not a GeoPackage"
    if kind == "sqlite_not_gpkg":
        with sqlite3.connect(dst) as c:
            c.execute("CREATE TABLE t (a INTEGER)")
        return "not a GeoPackage"
    if kind == "gpkg_not_treeloc":
        import pyogrio.raw
        import shapely

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            pyogrio.raw.write(
                str(dst),
                np.asarray(shapely.to_wkb(shapely.points([1.0], [2.0])), dtype=object),
                [np.array([1])],
                ["a"],
                layer="fields",
                driver="GPKG",
                geometry_type="Point",
            )
        return "not a treeloc map"
    shutil.copyfile(src, dst)
    if kind == "truncated":
        data = dst.read_bytes()
        dst.write_bytes(data[: len(data) // 3])
        return "corrupt"
    sql = {
        "bad_geometry": "UPDATE rows SET geom = x'475000' WHERE fid = 1",
        "bad_wkb": "UPDATE rows SET geom = x'4750000100000000FFFFFFFFFFFFFFFF' WHERE fid = 1",
        "bad_signature": "UPDATE signatures SET height = x'010203' WHERE fid = 1",
        "missing_signature": "DELETE FROM signatures WHERE fid = 1",
        "null_column": "UPDATE side_trees SET x = NULL WHERE fid = 1",
        "bad_status": "UPDATE trees SET status = 'stolen' WHERE fid = 1",
        "orphan": "UPDATE side_trees SET plant_id = 987654 WHERE fid = 1",
        "bad_json": "UPDATE metadata SET value = '{' WHERE key = 'config'",
        "no_trees": "DELETE FROM side_trees",
        "no_contents": "DROP TABLE gpkg_contents",
    }[kind]
    with sqlite3.connect(dst) as c:
        c.execute("PRAGMA foreign_keys = OFF")
        for (name,) in c.execute(
            "SELECT name FROM sqlite_master WHERE type = 'trigger'"
        ).fetchall():
            c.execute(f'DROP TRIGGER "{name}"')  # GDAL's R-tree triggers need GDAL's SQL functions
        c.execute(sql)
    return {"no_trees": "the map holds no trees", "no_contents": "corrupt map"}.get(
        kind, "corrupt map"
    )


@pytest.mark.parametrize(
    "kind",
    [
        "garbage",
        "sqlite_not_gpkg",
        "gpkg_not_treeloc",
        "truncated",
        "bad_geometry",
        "bad_wkb",
        "bad_signature",
        "missing_signature",
        "null_column",
        "bad_status",
        "orphan",
        "bad_json",
        "no_trees",
        "no_contents",
    ],
)
def test_a_bad_map_is_one_line_naming_it(
    orchard: dict[str, Path], tmp_path: Path, kind: str
) -> None:
    bad = tmp_path / f"{kind}.gpkg"
    needle = _corrupt(kind, orchard["gpkg"], bad)
    if kind == "no_trees":
        # an empty map reads (and exports), but localising or updating against it is an error
        assert read_map(bad).n_trees == 0
        for args in (
            ["localise", str(orchard["repeat"]), "-m", str(bad), "-o", str(tmp_path / "m.csv")],
            ["update", str(bad), str(orchard["repeat"])],
        ):
            res = CliRunner().invoke(app, args)
            assert res.exit_code == 2 and res.output.strip() == f"treeloc: error: {bad}: {needle}"
        assert not (tmp_path / "m.csv").exists()
        return
    with pytest.raises(InputError) as info:
        read_map(bad)
    msg = str(info.value)
    assert needle in msg and str(bad) in msg and "\n" not in msg, msg
    if kind in ("garbage", "sqlite_not_gpkg", "gpkg_not_treeloc"):
        assert ("not a GeoPackage" in msg) == (kind != "gpkg_not_treeloc")
    out = tmp_path / "plants.csv"
    res = CliRunner().invoke(app, ["export", str(bad), "--plants", str(out)])
    assert res.exit_code == 2
    assert len(res.output.strip().splitlines()) == 1 and "Traceback" not in res.output
    assert not out.exists()


@pytest.mark.parametrize("name", ["map.csv", "map.shp", "map"])
def test_a_map_named_without_gpkg_is_still_a_geopackage(
    orchard: dict[str, Path], tmp_path: Path, name: str
) -> None:
    """GDAL picks a driver by the file name when it reopens the file to add a layer: `-o
    map.csv` was an internal error (the CSV driver); the layers are written under a .gpkg name."""
    from treeloc.io.mapfile import read_map, write_map

    m = read_map(orchard["gpkg"])
    out = tmp_path / name
    write_map(out, m)
    assert sorted(p.name for p in tmp_path.iterdir()) == [name]  # no temporary left
    back = read_map(out)
    assert back.n_trees == m.n_trees and back.n_plants == m.n_plants
    with sqlite3.connect(out) as conn:
        assert conn.execute("PRAGMA application_id").fetchone()[0] == 0x47504B47  # 'GPKG'


def test_writing_a_map_leaves_gdals_settings_as_they_were(
    orchard: dict[str, Path], tmp_path: Path
) -> None:
    import pyogrio

    from treeloc.io.mapfile import GDAL_WRITE_OPTIONS

    m = read_map(orchard["gpkg"])
    names = list(GDAL_WRITE_OPTIONS)
    pyogrio.set_gdal_config_options({names[0]: "NORMAL", names[1]: None})
    try:
        write_map(tmp_path / "copy.gpkg", m)
        assert pyogrio.get_gdal_config_option(names[0]) == "NORMAL"
        assert pyogrio.get_gdal_config_option(names[1]) is None
    finally:
        pyogrio.set_gdal_config_options({names[0]: None})
    _same(m, read_map(tmp_path / "copy.gpkg"))
    validate(tmp_path / "copy.gpkg")
