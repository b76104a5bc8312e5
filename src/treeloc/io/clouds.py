"""PLY and PCD point files with a per-point time (CONTRACT: ``POINTS -t TRAJECTORY``).

A points file holds ``x, y, z`` (any float or integer type) and one time field, the first of
:data:`TIME_FIELDS` present (case-insensitive), in seconds on the trajectory's clock, in the
trajectory's frame. PLY is read with ``plyfile`` (ASCII and binary, memory-mapped), PCD with
``pypcd4`` (``binary`` and ``binary_compressed``; ``ascii`` is parsed here with any whitespace,
which PCL writes and hand-edited files hold). Coordinates become float64 and the origin is
subtracted before anything else touches them.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from treeloc.errors import InputError
from treeloc.io.atomic import atomic_path

#: accepted names of the per-point time field, in order of preference
TIME_FIELDS = ("gps_time", "time", "timestamp", "t")
#: suffixes of the point files :func:`read_point_file` reads
POINT_SUFFIXES = (".las", ".laz", ".ply", ".pcd")

Points = tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]


def time_field(names: list[str] | tuple[str, ...]) -> str | None:
    """The field of ``names`` that holds per-point time (see :data:`TIME_FIELDS`), or None."""
    lower = {n.lower(): n for n in names}
    return next((lower[f] for f in TIME_FIELDS if f in lower), None)


def _columns(path: Path, names: list[str], get, origin) -> Points:  # type: ignore[no-untyped-def]
    lower = {n.lower(): n for n in names}
    missing = [c for c in ("x", "y", "z") if c not in lower]
    if missing:
        raise InputError(path, f"has no field(s) {', '.join(missing)} (fields: {', '.join(names)})")
    tname = time_field(names)
    if tname is None:
        raise InputError(
            path,
            f"has no per-point time field ({' / '.join(TIME_FIELDS)}; fields: {', '.join(names)})",
        )
    t = np.asarray(get(tname), dtype=np.float64).reshape(-1)
    n = t.shape[0]
    if n == 0:
        raise InputError(path, "holds no points")
    if origin is None:
        origin = np.zeros(3)
    origin = np.asarray(origin, dtype=np.float64)
    xyz = np.empty((n, 3), dtype=np.float64)
    for k, c in enumerate("xyz"):
        xyz[:, k] = np.asarray(get(lower[c]), dtype=np.float64).reshape(-1)
        xyz[:, k] -= origin[k]
    finite = np.isfinite(xyz).all(axis=1)
    if not np.all(np.isfinite(t[finite])):
        raise InputError(path, f"time field {tname!r} holds NaN or inf")
    if not finite.all():  # organised clouds mark missing returns with NaN coordinates
        xyz, t = xyz[finite], t[finite]
        if t.size == 0:
            raise InputError(path, "holds no finite points")
    return xyz, t, origin


def read_ply(path: str | Path, origin: NDArray[np.float64] | None = None) -> Points:
    """Read a PLY file's ``vertex`` element.

    Parameters
    ----------
    path : the file (ASCII or binary PLY).
    origin : (3,) float64 subtracted from the coordinates (default: zeros).

    Returns
    -------
    xyz : (N, 3) float64 m relative to ``origin``; time : (N,) float64 s; origin : (3,).
    """
    from plyfile import PlyData

    path = Path(path)
    if not path.is_file():
        raise InputError(path, "no such file")
    try:
        ply = PlyData.read(str(path))
        vertex = ply["vertex"]
        data = vertex.data
    except KeyError:
        raise InputError(path, "PLY file has no 'vertex' element") from None
    except Exception as exc:  # plyfile raises several types for a corrupt file
        raise InputError(path, f"not a readable PLY file ({type(exc).__name__}: {exc})") from None
    names = [p.name for p in vertex.properties]
    return _columns(path, names, lambda name: data[name], origin)


def _read_pcd_ascii(path: Path, fh, metadata):  # type: ignore[no-untyped-def]
    dtype = metadata.build_dtype()
    if metadata.points == 0:
        return np.empty(0, dtype)
    flat = np.loadtxt(fh, dtype=np.float64, ndmin=2)
    if flat.shape[1] != sum(metadata.count):
        raise InputError(
            path, f"PCD rows have {flat.shape[1]} values, the header {sum(metadata.count)}"
        )
    out = np.empty(flat.shape[0], dtype)
    col = 0
    for name, count in zip(dtype.names, metadata.count, strict=True):
        out[name] = flat[:, col] if count == 1 else flat[:, col : col + count]
        col += count
    return out


def read_pcd(path: str | Path, origin: NDArray[np.float64] | None = None) -> Points:
    """Read a PCD file (``ascii``, ``binary`` or ``binary_compressed``).

    Parameters and returns as :func:`read_ply`. The header's ``VIEWPOINT`` is not applied
    (points are taken to be in the trajectory's frame already).
    """
    from pypcd4.pypcd4 import Encoding, MetaData, PointCloud

    path = Path(path)
    if not path.is_file():
        raise InputError(path, "no such file")
    try:
        with path.open("rb") as fh:
            lines: list[str] = []
            for bline in fh:
                line = bline.decode("utf-8").strip()
                if not line or line.startswith("#"):
                    continue
                lines.append(line)
                if line.upper().startswith("DATA"):
                    break
            metadata = MetaData.parse_header(lines)
            if metadata.data == Encoding.ASCII:
                data = _read_pcd_ascii(path, fh, metadata)
            else:
                data = PointCloud.from_path(path).pc_data
    except InputError:
        raise
    except Exception as exc:  # pydantic, lzf, numpy and decoding errors for a bad file
        msg = str(exc).splitlines()[0] if str(exc) else ""
        raise InputError(path, f"not a readable PCD file ({type(exc).__name__}: {msg})") from None
    names = list(metadata.fields)
    if len(data) != metadata.points:
        raise InputError(
            path, f"PCD header says {metadata.points} points, the data holds {len(data)}"
        )
    return _columns(path, names, lambda name: data[name], origin)


def read_point_file(path: str | Path, origin: NDArray[np.float64] | None = None) -> Points:
    """Read any accepted points file (LAS/LAZ, PLY, PCD) by its suffix."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix in (".las", ".laz"):
        from treeloc.io.las import read_points

        return read_points(path, origin)
    if suffix == ".ply":
        return read_ply(path, origin)
    if suffix == ".pcd":
        return read_pcd(path, origin)
    raise InputError(
        path, f"unknown points file type {suffix!r} (need one of {', '.join(POINT_SUFFIXES)})"
    )


def write_ply(
    path: str | Path,
    xyz: NDArray[np.float64],
    time: NDArray[np.float64],
    origin: NDArray[np.float64] | None = None,
    binary: bool = True,
    overwrite: bool = True,
) -> None:
    """Write points (``origin + xyz``, float64) and ``gps_time`` (float64 s) as PLY, atomically."""
    from plyfile import PlyData, PlyElement

    origin = np.zeros(3) if origin is None else np.asarray(origin, dtype=np.float64)
    v = np.empty(len(time), dtype=[("x", "f8"), ("y", "f8"), ("z", "f8"), ("gps_time", "f8")])
    for k, c in enumerate("xyz"):
        v[c] = xyz[:, k] + origin[k]
    v["gps_time"] = time
    ply = PlyData([PlyElement.describe(v, "vertex")], text=not binary)
    with atomic_path(path, overwrite=overwrite) as tmp:
        ply.write(str(tmp))


def write_pcd(
    path: str | Path,
    xyz: NDArray[np.float64],
    time: NDArray[np.float64],
    origin: NDArray[np.float64] | None = None,
    encoding: str = "binary_compressed",
    overwrite: bool = True,
) -> None:
    """Write points (``origin + xyz``, float64) and ``gps_time`` (float64 s) as PCD, atomically.

    ``encoding`` is ``ascii``, ``binary`` or ``binary_compressed``.
    """
    from pypcd4.pypcd4 import Encoding, PointCloud

    origin = np.zeros(3) if origin is None else np.asarray(origin, dtype=np.float64)
    cols = [xyz[:, k] + origin[k] for k in range(3)] + [np.asarray(time, dtype=np.float64)]
    pc = PointCloud.from_points(cols, ("x", "y", "z", "gps_time"), (np.float64,) * 4)
    with atomic_path(path, overwrite=overwrite) as tmp:
        pc.save(tmp, encoding=Encoding(encoding))
