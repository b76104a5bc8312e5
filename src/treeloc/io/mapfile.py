"""The tree map as a GeoPackage (CONTRACT: MAP.gpkg), readable by QGIS and any OGR reader.

Layers (features) and tables (attributes), format 2:

- ``trees`` (points): one feature per plant (physical tree) at its trunk, every status:
  ``plant_id`` (unique), ``x, y, height, width, volume, n_sides, status, line_id, along_m``;
- ``side_trees`` (points): one feature per tree per row side (a localisation state) at its
  trunk estimate: ``tree_id`` (unique), ``plant_id``, ``row_id``, ``row_index`` (order along the
  pass; ``index`` in TREES.csv), ``x, y, width, height, volume, n_points, small`` (BOOLEAN),
  ``time, s_m, slice_start, slice_stop``;
- ``rows`` (lines): the smoothed vehicle path of each row pass, in scanning order, with its line
  of trees (``line_id``) and the side of it (``line_side``);
- ``lines`` (lines): the axis of each line of trees (``along_m`` is measured along it);
- ``signatures``: per side tree (``tree_id``), its height and volume signatures (float32 blobs);
- ``row_slices``: per pass (``row_id``), the slice height/volume profiles;
- ``surveys``: every survey recorded (``survey_id``; 0 is the mapping survey), with the
  checksums of its files;
- ``history``: one row per observation of a side tree (``plant_id, survey_id, tree_id, time,
  height, width, volume, probability, x, y``), indexed on ``plant_id``;
- ``plant_history`` (view): the history with each survey's date and the plant's status, one row
  per observation; ``plant_latest`` (view): each plant's latest observation, one row per plant
  (join it to ``trees`` on ``plant_id`` in QGIS);
- ``match_likelihood``, ``metadata``: L(d) and treeloc version, format, config, inputs; the
  provenance is also in ``gpkg_metadata`` (GDAL's metadata), where GIS tools show it.

Every attribute table has an ``fid INTEGER PRIMARY KEY`` and its key as a UNIQUE column (so
OGR readers show the key); the ``history`` and ``side_trees`` plant ids reference
``trees(plant_id)`` (OGR reports the one-to-many relationships). With no CRS the layers use the
GeoPackage's undefined Cartesian SRS (srs_id -1). The file passes GDAL's ``validate_gpkg.py``.

Writes are atomic: :func:`write_map` writes a temporary file and renames it into place;
:func:`apply_update` (``treeloc update``) copies the map, changes the copy in one transaction and
renames it into place. Maps of format 1 (treeloc 0.2 before plants: per-side trees in the
``trees`` layer) are still read, their plants associated on reading; updating one writes
format 2.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import sqlite3
import struct
import warnings
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from treeloc.config import TreelocConfig
from treeloc.errors import InputError
from treeloc.io.atomic import atomic_path
from treeloc.likelihood import MatchLikelihood, default_match_likelihood
from treeloc.plants import LINE_COLUMNS, PLANT_COLUMNS, LineTable, PlantTable
from treeloc.signatures import Signatures
from treeloc.treemap import (
    HISTORY_COLUMNS,
    ROW_COLUMNS,
    SURVEY_COLUMNS,
    TREE_COLUMNS,
    HistoryTable,
    RowSlices,
    RowTable,
    SurveyTable,
    TreeMap,
    TreeTable,
)

__all__ = [
    "FORMAT_VERSION",
    "apply_update",
    "read_history",
    "read_map",
    "survey_fingerprint",
    "update_likelihood",
    "write_map",
]

#: the map format written by this version (1: per-side trees only, before plants)
FORMAT_VERSION = 2
_SQLITE_MAGIC = b"SQLite format 3\x00"
_GPKG_APPLICATION_ID = 0x47504B47
_REQUIRED = ("trees", "side_trees", "rows", "signatures", "metadata", "surveys", "history")
_REQUIRED_V1 = ("trees", "rows", "signatures", "metadata")
#: side_trees columns in file order: TREE_COLUMNS with ``plant_id`` after ``tree_id`` and
#: ``index`` named ``row_index``
_SIDE_COLUMNS = (
    "tree_id",
    "plant_id",
    *("row_index" if c == "index" else c for c in TREE_COLUMNS if c != "tree_id"),
)
_ROW_FILE_COLUMNS = (*ROW_COLUMNS, "line_id", "line_side")
_NOW = "strftime('%Y-%m-%dT%H:%M:%fZ','now')"


# --- geometry blobs (GeoPackage binary: header, optional envelope, WKB) -----------------------


def _point_blob(x: float, y: float, srs_id: int) -> bytes:
    return b"GP\x00\x01" + struct.pack("<i", srs_id) + struct.pack("<BIdd", 1, 1, x, y)


def _wkb(blob: bytes) -> bytes:
    """The WKB of a GeoPackage geometry blob; a malformed blob is a ValueError."""
    if not isinstance(blob, bytes | memoryview) or len(blob) < 8 or bytes(blob[:2]) != b"GP":
        raise ValueError("a geometry is not a GeoPackage geometry blob")
    flags = blob[3]
    code = (flags >> 1) & 0x7
    if code > 4:
        raise ValueError("a geometry blob has an invalid envelope code")
    env = (0, 32, 48, 48, 64)[code]
    if len(blob) < 8 + env + 5:
        raise ValueError("a geometry blob is truncated")
    return bytes(blob[8 + env :])


def _st_functions(conn: sqlite3.Connection) -> None:
    """The SQL functions GDAL's R-tree triggers call, for inserts made without GDAL."""
    import shapely

    def bounds(blob: bytes) -> tuple[float, float, float, float]:
        return tuple(shapely.bounds(shapely.from_wkb(_wkb(blob))).tolist())  # type: ignore[return-value]

    def is_empty(blob: bytes | None) -> int:
        return 1 if blob is None or (blob[3] >> 4) & 1 else 0

    conn.create_function("ST_IsEmpty", 1, is_empty, deterministic=True)
    for k, name in enumerate(("ST_MinX", "ST_MinY", "ST_MaxX", "ST_MaxY")):
        conn.create_function(
            name, 1, lambda b, k=k: None if b is None else bounds(b)[k], deterministic=True
        )


# --- writing ----------------------------------------------------------------------------------


def _blob(a: NDArray[np.generic]) -> bytes:
    return np.ascontiguousarray(a, dtype="<f4").tobytes()


def _unblob(b: bytes) -> NDArray[np.float64]:
    if not isinstance(b, bytes) or len(b) % 4:
        raise ValueError("a signature blob is not float32 values")
    return np.frombuffer(b, dtype="<f4").astype(np.float64)


def _register_attributes(conn: sqlite3.Connection, table: str, description: str) -> None:
    conn.execute(
        "INSERT INTO gpkg_contents (table_name, data_type, identifier, description, last_change) "
        f"VALUES (?, 'attributes', ?, ?, {_NOW})",
        (table, table, description),
    )


def _metadata(tree_map: TreeMap) -> dict[str, object]:
    return {
        **dict(tree_map.provenance),
        "format": FORMAT_VERSION,
        "config": tree_map.config.model_dump(mode="json"),
        "crs": tree_map.crs,
    }


def _json_items(table: Mapping[str, object]) -> list[tuple[str, str]]:
    return [
        (k, json.dumps(np.asarray(v).tolist() if isinstance(v, np.ndarray) else v))
        for k, v in table.items()
    ]


def _points(x: NDArray[np.float64], y: NDArray[np.float64]) -> NDArray[np.object_]:
    import shapely

    return (
        np.asarray(shapely.to_wkb(shapely.points(x, y)), dtype=object)
        if len(x)
        else np.empty(0, dtype=object)
    )


def _lines(paths: list[NDArray[np.float64]]) -> NDArray[np.object_]:
    import shapely

    return (
        np.asarray(shapely.to_wkb([shapely.linestrings(p) for p in paths]), dtype=object)
        if paths
        else np.empty(0, dtype=object)
    )


def _write_layers(tmp: Path, m: TreeMap) -> None:
    if tmp.suffix.lower() != ".gpkg":
        # GDAL picks a driver by the name when it reopens the file to append a layer (map.csv:
        # the CSV driver): the layers are written under a .gpkg name, then moved to ``tmp``
        named = tmp.with_name(tmp.name + ".gpkg")
        try:
            _write_layers(named, m)
            os.replace(named, tmp)
        finally:
            named.unlink(missing_ok=True)
        return
    import pyogrio.raw

    layer_opts = {"SRID": "-1"} if m.crs is None else None
    meta = _metadata(m)
    dataset_meta = {
        "treeloc_format": str(FORMAT_VERSION),
        "treeloc_version": str(meta.get("treeloc_version", "")),
        "treeloc_provenance": json.dumps({k: v for k, v in meta.items() if k != "config"}),
    }
    p, t, r, ln = m.plants, m.trees, m.rows, m.lines
    rows_paths = (
        list(r.paths)
        if r.paths
        else [np.array([[a, b], [c, d]]) for a, b, c, d in zip(r.x0, r.y0, r.x1, r.y1, strict=True)]
    )
    layers = [
        (
            "trees",
            "Point",
            _points(p.x, p.y),
            {
                c: p.column(c).astype(object) if c == "status" else p.column(c)
                for c in PLANT_COLUMNS
            },
            "one point per plant (physical tree) at its trunk",
        ),
        (
            "side_trees",
            "Point",
            _points(t.x, t.y),
            {c: (t.column("index") if c == "row_index" else t.column(c)) for c in _SIDE_COLUMNS},
            "one point per tree per row side (localisation state) at its trunk estimate",
        ),
        (
            "rows",
            "LineString",
            _lines(rows_paths),
            {c: r.column(c) for c in _ROW_FILE_COLUMNS},
            "row passes: smoothed vehicle path in scanning order",
        ),
        (
            "lines",
            "LineString",
            _lines(
                [
                    np.array([[a, b], [c, d]])
                    for a, b, c, d in zip(ln.x0, ln.y0, ln.x1, ln.y1, strict=True)
                ]
            ),
            {c: ln.column(c) for c in LINE_COLUMNS},
            "lines of trees: the axis along_m is measured on",
        ),
    ]
    with warnings.catch_warnings(), _gdal_options(GDAL_WRITE_OPTIONS):
        # A survey frame may have no known CRS: the layers then use the undefined Cartesian SRS.
        warnings.filterwarnings("ignore", message=".*'crs' was not provided.*")
        for k, (name, gtype, geom, fields, description) in enumerate(layers):
            pyogrio.raw.write(
                str(tmp),
                geom,
                list(fields.values()),
                list(fields),
                layer=name,
                driver="GPKG",
                geometry_type=gtype,
                crs=m.crs,
                append=k > 0,
                layer_options=layer_opts,
                dataset_metadata=dataset_meta if k == 0 else None,
                layer_metadata={"DESCRIPTION": description},
            )


#: GDAL's settings while it writes the layers of a temporary copy: :func:`_fast`'s, for the
#: same reason (the copy is synced and renamed into place once complete); a sync per layer
#: was ~20 ms of each map written on the benchmark machine
GDAL_WRITE_OPTIONS = {"OGR_SQLITE_SYNCHRONOUS": "OFF", "OGR_SQLITE_JOURNAL": "MEMORY"}


@contextmanager
def _gdal_options(options: Mapping[str, str]) -> Iterator[None]:
    """GDAL configuration ``options`` within the block, the previous values restored after."""
    import pyogrio

    before = {k: pyogrio.get_gdal_config_option(k) for k in options}
    pyogrio.set_gdal_config_options(dict(options))
    try:
        yield
    finally:
        pyogrio.set_gdal_config_options(before)


def _create_tables(conn: sqlite3.Connection) -> None:
    ddl = [
        'CREATE UNIQUE INDEX "trees_plant_id" ON "trees" ("plant_id")',
        'CREATE UNIQUE INDEX "side_trees_tree_id" ON "side_trees" ("tree_id")',
        'CREATE INDEX "side_trees_plant_id" ON "side_trees" ("plant_id")',
        'CREATE INDEX "side_trees_row" ON "side_trees" ("row_id", "row_index")',
        'CREATE UNIQUE INDEX "rows_row_id" ON "rows" ("row_id")',
        'CREATE UNIQUE INDEX "lines_line_id" ON "lines" ("line_id")',
        "CREATE TABLE signatures (fid INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL, tree_id INTEGER "
        "NOT NULL UNIQUE, "
        "n_slices INTEGER NOT NULL, height BLOB NOT NULL, volume BLOB NOT NULL)",
        "CREATE TABLE row_slices (fid INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL, row_id INTEGER "
        "NOT NULL UNIQUE, "
        "s0_m REAL, slice_width_m REAL, n_slices INTEGER, height BLOB, volume BLOB)",
        "CREATE TABLE match_likelihood (fid INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL, name TEXT "
        "NOT NULL UNIQUE, value TEXT)",
        "CREATE TABLE metadata (fid INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL, key TEXT NOT NULL "
        "UNIQUE, value TEXT)",
        "CREATE TABLE surveys (fid INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL, survey_id INTEGER "
        "NOT NULL UNIQUE, "
        "kind TEXT, recorded_utc DATETIME, fingerprint TEXT, inputs TEXT, n_observed INTEGER, "
        "n_recorded INTEGER, "
        "n_new INTEGER, n_missing INTEGER, forced BOOLEAN, time_start REAL, time_end REAL)",
        "CREATE TABLE history (fid INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL, "
        'plant_id INTEGER NOT NULL REFERENCES "trees" ("plant_id"), '
        "survey_id INTEGER NOT NULL REFERENCES surveys (survey_id), tree_id INTEGER NOT NULL, "
        "time REAL, height REAL, width REAL, volume REAL, probability REAL, x REAL, y REAL)",
        # one row per observation, with its survey's date and its plant's status
        "CREATE VIEW plant_history AS SELECT h.fid AS fid, h.plant_id AS plant_id, h.survey_id AS "
        "survey_id, "
        "s.recorded_utc AS recorded_utc, h.tree_id AS tree_id, h.time AS time, h.height AS height, "
        "h.width AS width, h.volume AS volume, h.probability AS probability, p.status AS status "
        'FROM history h JOIN surveys s ON s.survey_id = h.survey_id JOIN "trees" p ON p.plant_id = '
        "h.plant_id",
        # one row per plant: its latest observation (a one-to-one join to the trees layer)
        "CREATE VIEW plant_latest AS SELECT p.fid AS fid, p.plant_id AS plant_id, h.survey_id AS "
        "survey_id, "
        "s.recorded_utc AS recorded_utc, h.height AS height, h.width AS width, h.volume AS volume, "
        'h.probability AS probability, p.status AS status FROM "trees" p '
        "JOIN history h ON h.fid = (SELECT h2.fid FROM history h2 WHERE h2.plant_id = p.plant_id "
        "ORDER BY h2.survey_id DESC, h2.probability DESC LIMIT 1) "
        "JOIN surveys s ON s.survey_id = h.survey_id",
    ]
    for statement in ddl:
        conn.execute(statement)
    for table, description in (
        (
            "signatures",
            "per side tree: height and volume signatures (float32 little-endian, one value per "
            "slice)",
        ),
        ("row_slices", "per row pass: slice height and volume profiles"),
        (
            "match_likelihood",
            "self-similarity match likelihood L(d) = P(D_same > d) table (JSON values)",
        ),
        (
            "metadata",
            "treeloc version, map format, configuration, inputs and checksums (JSON values)",
        ),
        (
            "surveys",
            "every survey recorded in the map (0: the mapping survey), with its files' checksums",
        ),
        ("history", "one row per observation of a per-side tree, per survey"),
        ("plant_history", "view: the history with each survey's date and the plant's status"),
        ("plant_latest", "view: each plant's latest observation (join to trees on plant_id)"),
    ):
        _register_attributes(conn, table, description)


#: created after the bulk inserts of a new map (faster than maintaining them row by row)
_HISTORY_INDEXES = (
    "CREATE INDEX history_plant_id ON history (plant_id, survey_id)",
    "CREATE INDEX history_survey_id ON history (survey_id)",
)


def _fast(conn: sqlite3.Connection) -> None:
    """Settings for writing a temporary copy: it is renamed into place only when complete (a
    crash leaves the previous file), so no rollback journal on disk and no fsync per commit."""
    conn.execute("PRAGMA journal_mode = MEMORY")
    conn.execute("PRAGMA synchronous = OFF")


def _insert_surveys(conn: sqlite3.Connection, s: SurveyTable) -> None:
    cols = list(SURVEY_COLUMNS)
    rows = [tuple(s.row(k)[c] for c in cols) for k in range(len(s))]
    # unknown text (e.g. when a format 1 map was made) is NULL, not an empty DATETIME
    rows = [
        tuple(int(v) if isinstance(v, bool) else (None if v == "" else v) for v in r) for r in rows
    ]
    conn.executemany(
        f"INSERT INTO surveys ({', '.join(cols)}) VALUES ({', '.join('?' * len(cols))})", rows
    )


def _insert_history(conn: sqlite3.Connection, h: HistoryTable) -> None:
    cols = list(HISTORY_COLUMNS)
    data = [h.column(c).tolist() for c in cols]
    conn.executemany(
        f"INSERT INTO history ({', '.join(cols)}) VALUES ({', '.join('?' * len(cols))})",
        zip(*data, strict=True),
    )


def _insert_signatures(conn: sqlite3.Connection, t: TreeTable) -> None:
    h, v = t.height_signature, t.volume_signature
    hb = np.ascontiguousarray(h.values, dtype="<f4").tobytes()
    vb = np.ascontiguousarray(v.values, dtype="<f4").tobytes()
    ho, vo = (4 * h.offsets).tolist(), (4 * v.offsets).tolist()
    lengths = np.diff(h.offsets).tolist()
    conn.executemany(
        "INSERT INTO signatures (tree_id, n_slices, height, volume) VALUES (?, ?, ?, ?)",
        (
            (tid, n, hb[ho[k] : ho[k + 1]], vb[vo[k] : vo[k + 1]])
            for k, (tid, n) in enumerate(zip(t.tree_id.tolist(), lengths, strict=True))
        ),
    )


def _write(tmp: Path, m: TreeMap) -> None:
    if m.history is None:
        raise ValueError("write_map needs the map's history (read it with history=True)")
    _write_layers(tmp, m)
    conn = sqlite3.connect(tmp)
    _fast(conn)
    try:
        with conn:
            _create_tables(conn)
            _insert_signatures(conn, m.trees)
            conn.executemany(
                "INSERT INTO row_slices (row_id, s0_m, slice_width_m, n_slices, height, volume) "
                "VALUES (?, ?, ?, ?, ?, ?)",
                (
                    (
                        int(rid),
                        d.s0_m,
                        d.slice_width_m,
                        int(d.height.shape[0]),
                        _blob(d.height),
                        _blob(d.volume),
                    )
                    for rid, d in m.rows.slices.items()
                ),
            )
            conn.executemany(
                "INSERT INTO match_likelihood (name, value) VALUES (?, ?)",
                _json_items(m.likelihood.to_table()),
            )
            conn.executemany(
                "INSERT INTO metadata (key, value) VALUES (?, ?)",
                ((k, json.dumps(v)) for k, v in _metadata(m).items()),
            )
            _insert_surveys(conn, m.surveys)
            _insert_history(conn, m.history)
            for statement in _HISTORY_INDEXES:
                conn.execute(statement)
    finally:
        conn.close()


def write_map(path: str | Path, tree_map: TreeMap, overwrite: bool = False) -> None:
    """Write a map GeoPackage (format :data:`FORMAT_VERSION`) atomically (module docstring)."""
    with atomic_path(Path(path), overwrite) as tmp:
        _write(tmp, tree_map)


# --- reading ----------------------------------------------------------------------------------


@contextmanager
def _open(p: Path) -> Iterator[tuple[sqlite3.Connection, int]]:
    """A read-only connection to a treeloc map and its format; bad files are InputErrors."""
    if not p.is_file():
        raise InputError(p, "no such map file")
    try:
        with p.open("rb") as fh:
            head = fh.read(len(_SQLITE_MAGIC))
    except OSError as exc:
        raise InputError(p, f"cannot read the map ({exc.strerror or exc})") from None
    if head != _SQLITE_MAGIC:
        raise InputError(p, "not a GeoPackage (not an SQLite database)")
    try:
        conn = sqlite3.connect(f"file:{p}?mode=ro", uri=True)
    except sqlite3.Error as exc:
        raise InputError(p, f"cannot open the map ({exc})") from None
    try:
        try:
            app_id = conn.execute("PRAGMA application_id").fetchone()[0]
            sql = "SELECT name FROM sqlite_master WHERE type IN ('table', 'view')"
            names = {r[0] for r in conn.execute(sql)}
        except sqlite3.DatabaseError as exc:
            raise InputError(p, f"corrupt or truncated map ({exc})") from None
        if "gpkg_contents" not in names:
            if app_id == _GPKG_APPLICATION_ID:
                raise InputError(p, "corrupt map (a GeoPackage without its gpkg_contents table)")
            raise InputError(p, "not a GeoPackage (an SQLite database without GeoPackage tables)")
        try:
            contents = {r[0] for r in conn.execute("SELECT table_name FROM gpkg_contents")} & names
            side = "side_trees" in contents
            missing = [t for t in (_REQUIRED if side else _REQUIRED_V1) if t not in contents]
            if not side and "trees" in contents and not missing:
                tree_cols = {r[1] for r in conn.execute('PRAGMA table_info("trees")')}
                if "tree_id" not in tree_cols:
                    missing = ["side_trees"]
        except sqlite3.DatabaseError as exc:
            raise InputError(p, f"corrupt map ({exc})") from None
        if missing:
            raise InputError(p, f"not a treeloc map (it lacks the table(s) {', '.join(missing)})")
        yield conn, FORMAT_VERSION if side else 1
    finally:
        conn.close()


def _columns(conn: sqlite3.Connection, sql: str, names: tuple[str, ...]) -> dict[str, NDArray[Any]]:
    rows = conn.execute(sql).fetchall()
    return {f: np.array([r[k] for r in rows]) for k, f in enumerate(names)}


def _numeric(cols: dict[str, NDArray[Any]], what: str) -> None:
    for name, a in cols.items():
        if a.size and a.dtype == object:
            raise ValueError(f"{what} column {name} holds non-numbers or NULLs")


def _paths(conn: sqlite3.Connection) -> list[NDArray[np.float64]]:
    import shapely

    geom_col = conn.execute(
        "SELECT column_name FROM gpkg_geometry_columns WHERE table_name='rows'"
    ).fetchone()
    if geom_col is None:
        raise ValueError("the rows layer has no geometry column")
    paths = []
    for (blob,) in conn.execute(f'SELECT "{geom_col[0]}" FROM rows ORDER BY row_id'):
        try:
            geom = shapely.from_wkb(_wkb(blob))
        except shapely.errors.ShapelyError as exc:
            raise ValueError(f"a row pass geometry is not valid WKB ({exc})") from None
        paths.append(np.asarray(shapely.get_coordinates(geom), dtype=np.float64))
    return paths


def _signatures(
    conn: sqlite3.Connection, tree_id: NDArray[np.int64]
) -> tuple[Signatures, Signatures]:
    rows = conn.execute("SELECT tree_id, height, volume FROM signatures").fetchall()
    by_id = {int(r[0]): (r[1], r[2]) for r in rows}
    missing = [int(t) for t in tree_id.tolist() if int(t) not in by_id]
    if missing:
        raise ValueError(f"tree {missing[0]} has no signature")
    h = [_unblob(by_id[int(t)][0]) for t in tree_id.tolist()]
    v = [_unblob(by_id[int(t)][1]) for t in tree_id.tolist()]
    return Signatures.from_list(h), Signatures.from_list(v)


def _key_values(conn: sqlite3.Connection, table: str, key: str) -> dict[str, Any]:
    return {str(k): json.loads(v) for k, v in conn.execute(f"SELECT {key}, value FROM {table}")}


def _read(conn: sqlite3.Connection, version: int, with_history: bool) -> dict[str, Any]:
    names = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type='table'")}
    out: dict[str, Any] = {}
    if version == 1:
        trees = _columns(
            conn,
            f"SELECT {', '.join(chr(34) + f + chr(34) for f in TREE_COLUMNS)} FROM trees ORDER BY "
            'row_id, "index"',
            TREE_COLUMNS,
        )
    else:
        side = _columns(
            conn,
            f"SELECT {', '.join(_SIDE_COLUMNS)} FROM side_trees ORDER BY row_id, row_index",
            _SIDE_COLUMNS,
        )
        trees = {("index" if k == "row_index" else k): v for k, v in side.items()}
        out["plants"] = _columns(
            conn, f"SELECT {', '.join(PLANT_COLUMNS)} FROM trees ORDER BY plant_id", PLANT_COLUMNS
        )
        out["lines"] = _columns(
            conn, f"SELECT {', '.join(LINE_COLUMNS)} FROM lines ORDER BY line_id", LINE_COLUMNS
        )
        out["surveys"] = _columns(
            conn,
            f"SELECT {', '.join(SURVEY_COLUMNS)} FROM surveys ORDER BY survey_id",
            SURVEY_COLUMNS,
        )
        if with_history:
            out["history"] = _columns(
                conn,
                f"SELECT {', '.join(HISTORY_COLUMNS)} FROM history ORDER BY fid",
                HISTORY_COLUMNS,
            )
            _numeric(out["history"], "history")
        _numeric({k: v for k, v in out["plants"].items() if k != "status"}, "trees")
    _numeric(trees, "side trees")
    row_cols = _ROW_FILE_COLUMNS if version >= 2 else ROW_COLUMNS
    out["rows"] = _columns(
        conn, f"SELECT {', '.join(row_cols)} FROM rows ORDER BY row_id", row_cols
    )
    _numeric(out["rows"], "rows")
    out["trees"] = trees
    out["paths"] = _paths(conn)
    out["signatures"] = _signatures(conn, np.asarray(trees["tree_id"], dtype=np.int64))
    slices: dict[int, RowSlices] = {}
    if "row_slices" in names:
        sql = "SELECT row_id, s0_m, slice_width_m, height, volume FROM row_slices ORDER BY row_id"
        for rid, s0, w, hb, vb in conn.execute(sql):
            slices[int(rid)] = RowSlices(float(s0), float(w), _unblob(hb), _unblob(vb))
    out["slices"] = slices
    out["likelihood"] = (
        _key_values(conn, "match_likelihood", "name") if "match_likelihood" in names else {}
    )
    out["metadata"] = _key_values(conn, "metadata", "key")
    return out


def read_map(path: str | Path, history: bool = True) -> TreeMap:
    """Read a map written by :func:`write_map` (or a format 1 map); a bad file is an
    :class:`InputError` of one line.

    Parameters
    ----------
    path : the GeoPackage.
    history : read the history too (``TreeMap.history`` is None otherwise: large maps with
        many surveys hold far more observations than trees).
    """
    p = Path(path)
    with _open(p) as (conn, version):
        try:
            data = _read(conn, version, history)
        except (
            sqlite3.Error,
            ValueError,
            TypeError,
            KeyError,
            IndexError,
            struct.error,
            json.JSONDecodeError,
        ) as exc:
            reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            raise InputError(p, f"corrupt map ({reason})") from None
    metadata = dict(data["metadata"])
    config_data = metadata.pop("config", {})
    crs = metadata.pop("crs", None)
    metadata.pop("format", None)
    try:
        config = TreelocConfig.model_validate(config_data)
    except ValueError as exc:
        raise InputError(
            p, f"the map's stored config is invalid ({str(exc).splitlines()[0]})"
        ) from None
    try:
        lik = (
            MatchLikelihood.from_table(data["likelihood"])
            if data["likelihood"]
            else default_match_likelihood()
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(p, f"the map's match likelihood table is invalid ({exc})") from None
    try:
        heights, volumes = data["signatures"]
        trees = TreeTable.from_columns(data["trees"], heights, volumes)
        rows = RowTable.from_columns(data["rows"], tuple(data["paths"]), data["slices"])
        if len(rows.paths) != len(rows):
            raise ValueError("row passes and their geometries differ in number")
        base = TreeMap(
            trees=trees,
            rows=rows,
            likelihood=lik,
            config=config,
            provenance=metadata,
            crs=str(crs) if crs is not None else None,
        )
        if version == 1:
            inputs = metadata.get("inputs", [])
            surveys = SurveyTable.from_columns(
                {
                    "survey_id": [0],
                    "kind": ["map"],
                    "recorded_utc": [_iso(metadata.get("created_unix"))],
                    "fingerprint": [survey_fingerprint(inputs)],
                    "inputs": [json.dumps(inputs)],
                    "n_observed": [len(trees)],
                    "n_recorded": [len(trees)],
                    "n_new": [0],
                    "n_missing": [0],
                    "forced": [False],
                    "time_start": [float(rows.t_start.min())],
                    "time_end": [float(rows.t_end.max())],
                }
            )
            legacy = dataclasses.replace(base, surveys=surveys).with_plants()
            return legacy if history else dataclasses.replace(legacy, history=None)
        plants = PlantTable.from_columns(data["plants"])
        if np.any(~np.isin(trees.plant_id, plants.plant_id)):
            raise ValueError("a side tree names a plant the map does not have")
        return dataclasses.replace(
            base,
            plants=plants,
            lines=LineTable.from_columns(data["lines"]),
            surveys=SurveyTable.from_columns(data["surveys"]),
            history=HistoryTable.from_columns(data["history"]) if history else None,
        )
    except (ValueError, TypeError, KeyError, IndexError) as exc:
        raise InputError(
            p, f"corrupt map ({str(exc).splitlines()[0] if str(exc) else type(exc).__name__})"
        ) from None


def read_history(path: str | Path, plant_id: int | None = None) -> HistoryTable:
    """The history of a map (or of one plant), ordered by plant, survey and recording; reads
    only the history table (an index on ``plant_id`` answers one plant at once)."""
    p = Path(path)
    with _open(p) as (conn, version):
        if version == 1:
            pass
        else:
            where = "" if plant_id is None else " WHERE plant_id = ?"
            args: tuple[int, ...] = () if plant_id is None else (int(plant_id),)
            try:
                rows = conn.execute(
                    f"SELECT {', '.join(HISTORY_COLUMNS)} FROM history{where} ORDER BY plant_id, "
                    "survey_id, fid",
                    args,
                ).fetchall()
                if plant_id is not None and not rows:
                    if (
                        conn.execute("SELECT 1 FROM trees WHERE plant_id = ?", args).fetchone()
                        is None
                    ):
                        raise InputError(p, f"the map has no plant {plant_id}")
            except sqlite3.Error as exc:
                raise InputError(p, f"corrupt map ({exc})") from None
            cols = {c: np.array([r[k] for r in rows]) for k, c in enumerate(HISTORY_COLUMNS)}
            try:
                _numeric(cols, "history")
                return HistoryTable.from_columns(cols) if rows else HistoryTable.empty()
            except (ValueError, TypeError) as exc:
                raise InputError(p, f"corrupt map ({exc})") from None
    h = read_map(p).history
    assert h is not None
    if plant_id is not None:
        if not np.any(h.plant_id == plant_id):
            raise InputError(p, f"the map has no plant {plant_id}")
        sel = np.flatnonzero(h.plant_id == plant_id)
        h = HistoryTable.from_columns({c: h.column(c)[sel] for c in HISTORY_COLUMNS})
    return h


def _iso(unix: object) -> str:
    """A Unix time as the GeoPackage DATETIME ``YYYY-MM-DDTHH:MM:SS.sssZ`` ("" if unknown)."""
    if not isinstance(unix, int | float) or not np.isfinite(unix):
        return ""
    import time

    return time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(unix)) + f".{int(unix % 1 * 1000):03d}Z"


def survey_fingerprint(inputs: object) -> str:
    """SHA-256 over the sorted checksums of a survey's files (``inputs``: [{path, sha256}])."""
    import hashlib

    sums = (
        sorted(str(i.get("sha256", "")) for i in inputs if isinstance(i, dict))
        if isinstance(inputs, list)
        else []
    )
    return hashlib.sha256("\n".join(sums).encode()).hexdigest() if sums else ""


# --- updating in place (atomically, through a copy) ----------------------------------------------


def update_likelihood(
    path: str | Path, likelihood: Mapping[str, object], extra_metadata: Mapping[str, object]
) -> None:
    """Replace a map's match likelihood (``treeloc calibrate``), atomically via a copy."""
    target = Path(path)
    with _open(target) as (_conn, version):
        pass
    with atomic_path(target, overwrite=True) as tmp:
        if version == 1:
            _write(tmp, read_map(target))
        else:
            shutil.copyfile(target, tmp)
        conn = sqlite3.connect(tmp)
        try:
            with conn:
                conn.execute("DELETE FROM match_likelihood")
                conn.executemany(
                    "INSERT INTO match_likelihood (name, value) VALUES (?, ?)",
                    _json_items(likelihood),
                )
                conn.executemany(
                    "INSERT INTO metadata (key, value) VALUES (?, ?) ON CONFLICT(key) DO UPDATE "
                    "SET value = excluded.value",
                    ((k, json.dumps(v)) for k, v in extra_metadata.items()),
                )
        finally:
            conn.close()


def apply_update(path: str | Path, update: Any, survey: Mapping[str, object]) -> None:
    """Write an inventory update (:class:`treeloc.inventory.InventoryUpdate`) into a map.

    The map is copied (a format 1 map is rewritten as format 2), the copy changed in one
    transaction (the survey, its history, new plants and per-side trees with signatures, the
    passes' new orders, statuses) and renamed into place: a failed or killed update leaves the
    previous map.

    Parameters
    ----------
    path : the map.
    update : InventoryUpdate
    survey : the new survey's row of the ``surveys`` table (every name of ``SURVEY_COLUMNS``).
    """
    target = Path(path)
    with _open(target) as (conn0, version):
        srs = conn0.execute(
            "SELECT srs_id FROM gpkg_geometry_columns WHERE table_name = 'trees'"
        ).fetchone()
    srs_id = int(srs[0]) if srs else -1
    with atomic_path(target, overwrite=True) as tmp:
        if version == 1:
            _write(tmp, read_map(target))
            conn1 = sqlite3.connect(tmp)
            srs_id = int(
                conn1.execute(
                    "SELECT srs_id FROM gpkg_geometry_columns WHERE table_name = 'trees'"
                ).fetchone()[0]
            )
            conn1.close()
        else:
            shutil.copyfile(target, tmp)
        conn = sqlite3.connect(tmp)
        _fast(conn)
        _st_functions(conn)
        try:
            with conn:
                _apply(conn, update, survey, srs_id)
        finally:
            conn.close()


def _apply(conn: sqlite3.Connection, u: Any, survey: Mapping[str, object], srs_id: int) -> None:
    _insert_surveys(conn, SurveyTable.from_columns({c: [survey[c]] for c in SURVEY_COLUMNS}))
    p: PlantTable = u.new_plants
    if len(p):
        cols = ["geom", *PLANT_COLUMNS]
        conn.executemany(
            f'INSERT INTO "trees" ({", ".join(cols)}) VALUES ({", ".join("?" * len(cols))})',
            [
                (
                    _point_blob(float(p.x[k]), float(p.y[k]), srs_id),
                    *[p.column(c)[k].item() for c in PLANT_COLUMNS],
                )
                for k in range(len(p))
            ],
        )
    t: TreeTable = u.new_trees
    if len(t):
        cols = ["geom", *_SIDE_COLUMNS]
        conn.executemany(
            f"INSERT INTO side_trees ({', '.join(cols)}) VALUES ({', '.join('?' * len(cols))})",
            [
                (
                    _point_blob(float(t.x[k]), float(t.y[k]), srs_id),
                    *[
                        (t.column("index") if c == "row_index" else t.column(c))[k].item()
                        for c in _SIDE_COLUMNS
                    ],
                )
                for k in range(len(t))
            ],
        )
        _insert_signatures(conn, t)
    for row, ids in u.row_orders.items():
        conn.executemany(
            "UPDATE side_trees SET row_index = ? WHERE tree_id = ?",
            [(k, int(i)) for k, i in enumerate(ids.tolist())],
        )
        conn.execute("UPDATE rows SET n_trees = ? WHERE row_id = ?", (len(ids), int(row)))
    conn.executemany(
        'UPDATE "trees" SET status = ? WHERE plant_id = ?',
        [
            (str(s), int(i))
            for i, s in zip(u.status_plant_id.tolist(), u.status_value.tolist(), strict=True)
        ],
    )
    _insert_history(conn, u.history)
    # contents: extents and change times of the layers that changed
    for table in ("trees", "side_trees"):
        if (table == "trees" and len(p)) or (table == "side_trees" and len(t)):
            conn.execute(
                f'UPDATE gpkg_contents SET min_x = (SELECT MIN(x) FROM "{table}"), max_x = (SELECT '
                f'MAX(x) FROM "{table}"), '
                f'min_y = (SELECT MIN(y) FROM "{table}"), max_y = (SELECT MAX(y) FROM "{table}") '
                "WHERE table_name = ?",
                (table,),
            )
    conn.execute(
        f"UPDATE gpkg_contents SET last_change = {_NOW} WHERE table_name IN "
        "('trees', 'side_trees', 'rows', 'signatures', 'surveys', 'history', 'plant_history', "
        "'plant_latest')"
    )
    conn.execute(
        "INSERT INTO metadata (key, value) VALUES ('last_update', ?) ON CONFLICT(key) DO UPDATE "
        "SET value = excluded.value",
        (json.dumps({"survey_id": int(u.survey_id), "recorded_utc": survey["recorded_utc"]}),),
    )
