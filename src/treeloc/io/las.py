"""LAS/LAZ points with GPS time (laspy + lazrs).

Reading removes the coordinate offset in float64 *before* anything else touches the numbers:
LAS stores scaled integers, so ``X * scale + (offset - origin)`` is exact to the scale.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from treeloc.errors import InputError
from treeloc.io.atomic import atomic_path
from treeloc.io.validate import check_points, read_las

#: LAS point formats that carry GPS time (4, 5, 9, 10 add wave packets, ignored here)
GPS_TIME_FORMATS = (1, 3, 4, 5, 6, 7, 8, 9, 10)
#: extra dimensions accepted as per-point time (seconds) in the other formats
EXTRA_TIME_NAMES = ("gps_time", "time", "timestamp", "t")


def _time_extra_dim(las) -> str | None:  # type: ignore[no-untyped-def]
    """The name of an extra dimension holding per-point time, if any."""
    names = {n.lower(): n for n in las.point_format.extra_dimension_names}
    return next((names[n] for n in EXTRA_TIME_NAMES if n in names), None)


def read_points(
    path: str | Path, origin: NDArray[np.float64] | None = None
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Read a LAS/LAZ file.

    Parameters
    ----------
    path : the file.
    origin : (3,) offset to subtract; default: the file's own LAS offset.

    Returns
    -------
    xyz : (N, 3) float64, metres relative to ``origin``.
    gps_time : (N,) float64.
    origin : (3,) float64.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "is a folder, not a file" if path.is_dir() else "no such file")
    las = read_las(path)  # every way a LAS/LAZ file can be bad: one line, naming it
    fmt = las.header.point_format.id
    time_name = "gps_time" if fmt in GPS_TIME_FORMATS else _time_extra_dim(las)
    if time_name is None:
        raise InputError(
            path,
            f"LAS point format {fmt} has no GPS time (need one of {GPS_TIME_FORMATS}, "
            f"or an extra dimension {' / '.join(EXTRA_TIME_NAMES)})",
        )
    n = len(las.points)
    scales = np.asarray(las.header.scales, dtype=np.float64)
    offsets = np.asarray(las.header.offsets, dtype=np.float64)
    if origin is None:
        origin = offsets.copy()
    origin = np.asarray(origin, dtype=np.float64)
    xyz = np.empty((n, 3), dtype=np.float64)
    for k, name in enumerate(("X", "Y", "Z")):
        raw = np.asarray(las.points[name], dtype=np.float64)
        xyz[:, k] = raw * scales[k] + (offsets[k] - origin[k])
    check_points(path, xyz, origin)
    gps_time = np.asarray(las.points[time_name], dtype=np.float64)
    if not np.all(np.isfinite(gps_time)):
        raise InputError(path, "GPS time holds NaN or inf")
    return xyz, gps_time, origin


def write_points(
    path: str | Path,
    xyz: NDArray[np.float64],
    gps_time: NDArray[np.float64],
    origin: NDArray[np.float64] | None = None,
    scale: float = 0.001,
    extra: dict[str, NDArray[np.generic]] | None = None,
    point_format: int = 6,
) -> None:
    """Write points (``origin + xyz``) as LAS 1.4 (format 6 by default); LAZ if the name ends .laz.

    The LAS offset is set to ``origin`` rounded to the metre, so coordinates keep full precision
    (``scale``, default 1 mm) at UTM magnitudes. Written atomically: a temporary file, then rename.
    """
    import laspy

    path = Path(path)
    origin = np.zeros(3) if origin is None else np.asarray(origin, dtype=np.float64)
    version = "1.4" if point_format >= 6 else "1.3" if point_format in (4, 5) else "1.2"
    header = laspy.LasHeader(point_format=point_format, version=version)
    header.offsets = np.round(origin)
    header.scales = np.array([scale, scale, scale])
    for name, values in (extra or {}).items():
        header.add_extra_dim(laspy.ExtraBytesParams(name=name, type=np.asarray(values).dtype))
    las = laspy.LasData(header)
    shift = origin - np.round(origin)
    las.X = np.round((xyz[:, 0] + shift[0]) / scale).astype(np.int64)
    las.Y = np.round((xyz[:, 1] + shift[1]) / scale).astype(np.int64)
    las.Z = np.round((xyz[:, 2] + shift[2]) / scale).astype(np.int64)
    las.gps_time = np.asarray(gps_time, dtype=np.float64)
    for name, values in (extra or {}).items():
        las[name] = values
    with atomic_path(path, overwrite=True) as tmp:
        las.write(tmp)
