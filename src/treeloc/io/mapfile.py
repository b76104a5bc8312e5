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
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from treeloc.errors import InputError
from treeloc.io.atomic import atomic_path
from treeloc.pipeline import SurveyTrees
from treeloc.signatures import Signatures

TREE_FIELDS = (
    "tree_id",
    "row_id",
    "index",
    "x",
    "y",
    "width",
    "height",
    "volume",
    "n_points",
    "small",
    "time",
    "s_m",
    "slice_start",
    "slice_stop",
)
ROW_FIELDS = ("row_id", "t_start", "t_end", "heading", "gear", "line_offset_m", "n_trees", "x0", "y0", "x1", "y1", "length_m")


@dataclass(frozen=True)
class MapData:
    """What a map holds, as arrays (coordinates absolute, survey frame).

    Attributes
    ----------
    trees : column name -> (K,) array, the fields of :data:`TREE_FIELDS`.
    rows : column name -> (R,) array, the fields of :data:`ROW_FIELDS`.
    row_paths : R arrays of shape (P, 2), each pass's path in scanning order.
    height_signature, volume_signature : per tree, in ``trees`` order.
    row_slices : row_id -> {"s0_m", "slice_width_m", "height", "volume"}.
    likelihood : the match likelihood's table (name -> list, number or string), possibly empty.
    metadata : key -> JSON-serialisable value.
    """

    trees: dict[str, NDArray[np.generic]]
    rows: dict[str, NDArray[np.generic]]
    row_paths: list[NDArray[np.float64]]
    height_signature: Signatures
    volume_signature: Signatures
    row_slices: dict[int, dict[str, NDArray[np.float64] | float]]
    likelihood: dict[str, object]
    metadata: dict[str, object]

    @property
    def n_trees(self) -> int:
        return int(self.trees["tree_id"].shape[0])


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


def write_map(path: str | Path, data: MapData, crs: str | None = None, overwrite: bool = False) -> None:
    """Write a map GeoPackage atomically (see module docstring)."""
    import warnings

    import pyogrio.raw

    target = Path(path)
    with atomic_path(target, overwrite) as tmp, warnings.catch_warnings():
        # A survey frame may have no known CRS: the layers are then written without one.
        warnings.filterwarnings("ignore", message=".*'crs' was not provided.*")
        t = data.trees
        tree_fields = list(TREE_FIELDS)
        pyogrio.raw.write(
            str(tmp),
            _wkb_points(np.asarray(t["x"], float), np.asarray(t["y"], float)),
            [np.asarray(t[f]).astype(np.int32) if f == "small" else np.asarray(t[f]) for f in tree_fields],
            tree_fields,
            layer="trees",
            driver="GPKG",
            geometry_type="Point",
            crs=crs,
        )
        r = data.rows
        pyogrio.raw.write(
            str(tmp),
            _wkb_lines(data.row_paths) if data.row_paths else np.empty(0, dtype=object),
            [np.asarray(r[f]) for f in ROW_FIELDS],
            list(ROW_FIELDS),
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
                        for tid, h, v in zip(t["tree_id"], data.height_signature, data.volume_signature, strict=True)
                    ),
                )
                _register_attributes(conn, "signatures", "per-tree height and volume signatures (float32 little-endian, one value per 0.2 m slice)")
                conn.execute("CREATE TABLE row_slices (row_id INTEGER PRIMARY KEY, s0_m REAL, slice_width_m REAL, n_slices INTEGER, height BLOB, volume BLOB)")
                conn.executemany(
                    "INSERT INTO row_slices VALUES (?, ?, ?, ?, ?, ?)",
                    (
                        (int(rid), float(d["s0_m"]), float(d["slice_width_m"]), int(np.asarray(d["height"]).shape[0]), _blob(np.asarray(d["height"])), _blob(np.asarray(d["volume"])))
                        for rid, d in data.row_slices.items()
                    ),
                )
                _register_attributes(conn, "row_slices", "per-pass slice height and volume profiles")
                conn.execute("CREATE TABLE match_likelihood (name TEXT PRIMARY KEY, value TEXT)")
                conn.executemany("INSERT INTO match_likelihood VALUES (?, ?)", _json_items(data.likelihood))
                _register_attributes(conn, "match_likelihood", "self-similarity match likelihood L(d) = P(D_same > d) table (JSON values)")
                conn.execute("CREATE TABLE metadata (key TEXT PRIMARY KEY, value TEXT)")
                conn.executemany("INSERT INTO metadata VALUES (?, ?)", ((k, json.dumps(v)) for k, v in data.metadata.items()))
                _register_attributes(conn, "metadata", "treeloc version, configuration, inputs and checksums")
        finally:
            conn.close()


def read_map(path: str | Path) -> MapData:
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
            cur = conn.execute(f"SELECT {', '.join(chr(34) + f + chr(34) for f in TREE_FIELDS)} FROM trees ORDER BY tree_id")
            rows_t = cur.fetchall()
            trees: dict[str, NDArray[np.generic]] = {}
            for k, f in enumerate(TREE_FIELDS):
                col = [r[k] for r in rows_t]
                if f in ("tree_id", "row_id", "index", "n_points", "slice_start", "slice_stop"):
                    trees[f] = np.array(col, dtype=np.int64)
                elif f == "small":
                    trees[f] = np.array(col, dtype=bool)
                else:
                    trees[f] = np.array(col, dtype=np.float64)
            geom_col = conn.execute("SELECT column_name FROM gpkg_geometry_columns WHERE table_name='rows'").fetchone()[0]
            cur = conn.execute(f"SELECT {', '.join(ROW_FIELDS)} FROM rows ORDER BY row_id")
            rows_r = cur.fetchall()
            rows: dict[str, NDArray[np.generic]] = {
                f: np.array([r[k] for r in rows_r], dtype=np.int64 if f in ("row_id", "gear", "n_trees") else np.float64)
                for k, f in enumerate(ROW_FIELDS)
            }
            # GeoPackage geometry blobs: a header then WKB; the header length depends on the envelope.
            paths = []
            for (blob,) in conn.execute(f'SELECT "{geom_col}" FROM rows ORDER BY row_id'):
                flags = blob[3]
                env = {0: 0, 1: 32, 2: 48, 3: 48, 4: 64}[(flags >> 1) & 0x7]
                paths.append(np.asarray(shapely.get_coordinates(shapely.from_wkb(bytes(blob[8 + env :])))))
            sig_rows = conn.execute("SELECT tree_id, height, volume FROM signatures ORDER BY tree_id").fetchall()
            heights = Signatures.from_list([_unblob(r[1]) for r in sig_rows])
            volumes = Signatures.from_list([_unblob(r[2]) for r in sig_rows])
            row_slices: dict[int, dict[str, NDArray[np.float64] | float]] = {}
            if "row_slices" in names:
                for rid, s0, w, _n, hb, vb in conn.execute("SELECT * FROM row_slices ORDER BY row_id"):
                    row_slices[int(rid)] = {"s0_m": float(s0), "slice_width_m": float(w), "height": _unblob(hb), "volume": _unblob(vb)}
            likelihood: dict[str, object] = {}
            if "match_likelihood" in names:
                likelihood = {str(k): json.loads(v) for k, v in conn.execute("SELECT name, value FROM match_likelihood")}
            metadata = {k: json.loads(v) for k, v in conn.execute("SELECT key, value FROM metadata")}
        finally:
            conn.close()
    except sqlite3.DatabaseError as exc:
        raise InputError(p, f"not a GeoPackage ({exc})") from None
    return MapData(
        trees=trees,
        rows=rows,
        row_paths=paths,
        height_signature=heights,
        volume_signature=volumes,
        row_slices=row_slices,
        likelihood=likelihood,
        metadata=metadata,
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


def map_data_from_result(result: SurveyTrees, metadata: Mapping[str, object], likelihood: Mapping[str, object] | None = None) -> MapData:
    """The map of a mapped survey: absolute coordinates, one row feature per pass."""
    origin = result.survey.origin
    t = result.trees
    trees: dict[str, NDArray[np.generic]] = {
        "tree_id": t.tree_id,
        "row_id": t.row_id,
        "index": t.index,
        "x": t.x + origin[0],
        "y": t.y + origin[1],
        "width": t.width,
        "height": t.height,
        "volume": t.volume,
        "n_points": t.n_points,
        "small": t.small,
        "time": t.time,
        "s_m": t.s_m,
        "slice_start": t.slice_start,
        "slice_stop": t.slice_stop,
    }
    paths = [p.row.path_xy + origin[:2] for p in result.passes]
    counts = np.bincount(t.row_id, minlength=max([p.row.row_id for p in result.passes], default=-1) + 1)
    rows: dict[str, NDArray[np.generic]] = {
        "row_id": np.array([p.row.row_id for p in result.passes], dtype=np.int64),
        "t_start": np.array([p.row.t_start for p in result.passes]),
        "t_end": np.array([p.row.t_end for p in result.passes]),
        "heading": np.array([p.row.heading for p in result.passes]),
        "gear": np.array([p.row.gear for p in result.passes], dtype=np.int64),
        "line_offset_m": np.array([p.line_offset_m for p in result.passes]),
        "n_trees": np.array([counts[p.row.row_id] for p in result.passes], dtype=np.int64),
        "x0": np.array([q[0, 0] for q in paths]),
        "y0": np.array([q[0, 1] for q in paths]),
        "x1": np.array([q[-1, 0] for q in paths]),
        "y1": np.array([q[-1, 1] for q in paths]),
        "length_m": np.array([p.row.length_m for p in result.passes]),
    }
    row_slices = {
        p.row.row_id: {
            "s0_m": p.features.s0_m,
            "slice_width_m": p.features.slice_width_m,
            "height": np.asarray(p.features.height, dtype=np.float64),
            "volume": np.asarray(p.features.volume, dtype=np.float64),
        }
        for p in result.passes
    }
    return MapData(
        trees=trees,
        rows=rows,
        row_paths=paths,
        height_signature=t.height_signature,
        volume_signature=t.volume_signature,
        row_slices=row_slices,  # type: ignore[arg-type]
        likelihood=dict(likelihood or {}),
        metadata=dict(metadata),
    )
