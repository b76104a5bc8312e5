"""The tree map as a GeoPackage (CONTRACT: MAP.gpkg), readable by QGIS and any OGR reader.

Layers and tables:

- ``trees`` (point layer): one feature per tree at its trunk estimate, with its attributes;
- ``rows`` (line layer): the smoothed vehicle path of each row pass, in scanning order;
- ``signatures`` (attribute table): per tree, its height and volume signatures (float32 blobs);
- ``row_slices`` (attribute table): per pass, the slice height/volume profiles;
- ``match_likelihood`` (attribute table): the self-similarity match likelihood table L(d);
- ``metadata`` (attribute table): treeloc version, config, inputs and their checksums.

Attribute tables are registered in ``gpkg_contents`` with ``data_type='attributes'``, per the
GeoPackage spec. The file is written to a temporary name beside the target and renamed into
place only when complete: a failure never leaves half a map.
"""

from __future__ import annotations

import json
import sqlite3
from collections.abc import Mapping
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from treeloc.config import TreelocConfig
from treeloc.errors import InputError
from treeloc.io.atomic import atomic_path
from treeloc.likelihood import MatchLikelihood, default_match_likelihood
from treeloc.signatures import Signatures
from treeloc.treemap import ROW_COLUMNS, TREE_COLUMNS, RowSlices, RowTable, TreeMap, TreeTable


def _wkb_points(x: NDArray[np.float64], y: NDArray[np.float64]) -> NDArray[np.object_]:
    import shapely

    return np.asarray(shapely.to_wkb(shapely.points(x, y)), dtype=object)


def _wkb_lines(paths: list[NDArray[np.float64]]) -> NDArray[np.object_]:
    import shapely

    return np.asarray(shapely.to_wkb([shapely.linestrings(p) for p in paths]), dtype=object)


def _blob(a: NDArray[np.generic]) -> bytes:
    return np.ascontiguousarray(a, dtype="<f4").tobytes()


def _unblob(b: bytes) -> NDArray[np.float64]:
    return np.frombuffer(b, dtype="<f4").astype(np.float64)


def _register_attributes(conn: sqlite3.Connection, table: str, description: str) -> None:
    conn.execute(
        "INSERT INTO gpkg_contents (table_name, data_type, identifier, description, last_change) "
        "VALUES (?, 'attributes', ?, ?, strftime('%Y-%m-%dT%H:%M:%fZ','now'))",
        (table, table, description),
    )


def _metadata(tree_map: TreeMap) -> dict[str, object]:
    return {
        **dict(tree_map.provenance),
        "config": tree_map.config.model_dump(mode="json"),
        "crs": tree_map.crs,
    }


def write_map(path: str | Path, tree_map: TreeMap, overwrite: bool = False) -> None:
    """Write a map GeoPackage atomically (see module docstring)."""
    import warnings

    import pyogrio.raw

    target = Path(path)
    crs = tree_map.crs
    t = tree_map.trees
    r = tree_map.rows
    with atomic_path(target, overwrite) as tmp, warnings.catch_warnings():
        # A survey frame may have no known CRS: the layers are then written without one.
        warnings.filterwarnings("ignore", message=".*'crs' was not provided.*")
        pyogrio.raw.write(
            str(tmp),
            _wkb_points(t.x, t.y),
            [t.column(f).astype(np.int32) if f == "small" else t.column(f) for f in TREE_COLUMNS],
            list(TREE_COLUMNS),
            layer="trees",
            driver="GPKG",
            geometry_type="Point",
            crs=crs,
        )
        pyogrio.raw.write(
            str(tmp),
            _wkb_lines(list(r.paths)) if r.paths else np.empty(0, dtype=object),
            [r.column(f) for f in ROW_COLUMNS],
            list(ROW_COLUMNS),
            layer="rows",
            driver="GPKG",
            geometry_type="LineString",
            crs=crs,
            append=True,
        )
        conn = sqlite3.connect(tmp)
        try:
            with conn:
                conn.execute("CREATE TABLE signatures (tree_id INTEGER PRIMARY KEY, n_slices INTEGER, height BLOB, volume BLOB)")
                conn.executemany(
                    "INSERT INTO signatures VALUES (?, ?, ?, ?)",
                    (
                        (int(tid), int(h.shape[0]), _blob(h), _blob(v))
                        for tid, h, v in zip(t.tree_id, t.height_signature, t.volume_signature, strict=True)
                    ),
                )
                _register_attributes(conn, "signatures", "per-tree height and volume signatures (float32 little-endian, one value per 0.2 m slice)")
                conn.execute("CREATE TABLE row_slices (row_id INTEGER PRIMARY KEY, s0_m REAL, slice_width_m REAL, n_slices INTEGER, height BLOB, volume BLOB)")
                conn.executemany(
                    "INSERT INTO row_slices VALUES (?, ?, ?, ?, ?, ?)",
                    (
                        (int(rid), d.s0_m, d.slice_width_m, int(d.height.shape[0]), _blob(d.height), _blob(d.volume))
                        for rid, d in r.slices.items()
                    ),
                )
                _register_attributes(conn, "row_slices", "per-pass slice height and volume profiles")
                conn.execute("CREATE TABLE match_likelihood (name TEXT PRIMARY KEY, value TEXT)")
                conn.executemany("INSERT INTO match_likelihood VALUES (?, ?)", _json_items(tree_map.likelihood.to_table()))
                _register_attributes(conn, "match_likelihood", "self-similarity match likelihood L(d) = P(D_same > d) table (JSON values)")
                conn.execute("CREATE TABLE metadata (key TEXT PRIMARY KEY, value TEXT)")
                conn.executemany("INSERT INTO metadata VALUES (?, ?)", ((k, json.dumps(v)) for k, v in _metadata(tree_map).items()))
                _register_attributes(conn, "metadata", "treeloc version, configuration, inputs and checksums")
        finally:
            conn.close()


def read_map(path: str | Path) -> TreeMap:
    """Read a map written by :func:`write_map`; a bad file is an :class:`InputError`."""
    import shapely

    p = Path(path)
    if not p.is_file():
        raise InputError(p, "no such map file")
    try:
        conn = sqlite3.connect(f"file:{p}?mode=ro", uri=True)
        try:
            names = {row[0] for row in conn.execute("SELECT table_name FROM gpkg_contents")}
            missing = {"trees", "rows", "signatures", "metadata"} - names
            if missing:
                raise InputError(p, f"not a treeloc map (missing {', '.join(sorted(missing))})")
            cur = conn.execute(f"SELECT {', '.join(chr(34) + f + chr(34) for f in TREE_COLUMNS)} FROM trees ORDER BY tree_id")
            rows_t = cur.fetchall()
            trees = {f: np.array([r[k] for r in rows_t]) for k, f in enumerate(TREE_COLUMNS)}
            geom_col = conn.execute("SELECT column_name FROM gpkg_geometry_columns WHERE table_name='rows'").fetchone()[0]
            cur = conn.execute(f"SELECT {', '.join(ROW_COLUMNS)} FROM rows ORDER BY row_id")
            rows_r = cur.fetchall()
            rows = {f: np.array([r[k] for r in rows_r]) for k, f in enumerate(ROW_COLUMNS)}
            # GeoPackage geometry blobs: a header then WKB; the header length depends on the envelope.
            paths = []
            for (blob,) in conn.execute(f'SELECT "{geom_col}" FROM rows ORDER BY row_id'):
                flags = blob[3]
                env = {0: 0, 1: 32, 2: 48, 3: 48, 4: 64}[(flags >> 1) & 0x7]
                paths.append(np.asarray(shapely.get_coordinates(shapely.from_wkb(bytes(blob[8 + env :])))))
            sig_rows = conn.execute("SELECT tree_id, height, volume FROM signatures ORDER BY tree_id").fetchall()
            heights = Signatures.from_list([_unblob(r[1]) for r in sig_rows])
            volumes = Signatures.from_list([_unblob(r[2]) for r in sig_rows])
            row_slices: dict[int, RowSlices] = {}
            if "row_slices" in names:
                for rid, s0, w, _n, hb, vb in conn.execute("SELECT * FROM row_slices ORDER BY row_id"):
                    row_slices[int(rid)] = RowSlices(float(s0), float(w), _unblob(hb), _unblob(vb))
            likelihood: dict[str, object] = {}
            if "match_likelihood" in names:
                likelihood = {str(k): json.loads(v) for k, v in conn.execute("SELECT name, value FROM match_likelihood")}
            metadata = {k: json.loads(v) for k, v in conn.execute("SELECT key, value FROM metadata")}
        finally:
            conn.close()
    except sqlite3.DatabaseError as exc:
        raise InputError(p, f"not a GeoPackage ({exc})") from None
    config_data = metadata.pop("config", {})
    crs = metadata.pop("crs", None)
    try:
        config = TreelocConfig.model_validate(config_data)
    except ValueError as exc:
        raise InputError(p, f"the map's stored config is invalid ({str(exc).splitlines()[0]})") from None
    try:
        lik = MatchLikelihood.from_table(likelihood) if likelihood else default_match_likelihood()
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(p, f"the map's match likelihood table is invalid ({exc})") from None
    return TreeMap(
        trees=TreeTable.from_columns(trees, heights, volumes),
        rows=RowTable.from_columns(rows, tuple(paths), row_slices),
        likelihood=lik,
        config=config,
        provenance=metadata,
        crs=str(crs) if crs is not None else None,
    )


def _json_items(table: Mapping[str, object]) -> list[tuple[str, str]]:
    return [(k, json.dumps(np.asarray(v).tolist() if isinstance(v, np.ndarray) else v)) for k, v in table.items()]


def update_likelihood(path: str | Path, likelihood: Mapping[str, object], extra_metadata: Mapping[str, object]) -> None:
    """Replace a map's match likelihood (``treeloc calibrate``), atomically via a copy."""
    import shutil

    target = Path(path)
    with atomic_path(target, overwrite=True) as tmp:
        shutil.copyfile(target, tmp)
        conn = sqlite3.connect(tmp)
        try:
            with conn:
                conn.execute("DELETE FROM match_likelihood")
                conn.executemany("INSERT INTO match_likelihood VALUES (?, ?)", _json_items(likelihood))
                conn.executemany("INSERT OR REPLACE INTO metadata VALUES (?, ?)", ((k, json.dumps(v)) for k, v in extra_metadata.items()))
        finally:
            conn.close()
