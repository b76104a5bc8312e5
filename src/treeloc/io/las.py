"""LAS/LAZ points with GPS time (laspy + lazrs).

Reading removes the coordinate offset in float64 *before* anything else touches the numbers:
LAS stores scaled integers, so ``X * scale + (offset - origin)`` is exact to the scale.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from treeloc.errors import InputError
from treeloc.io.atomic import atomic_path
from treeloc.io.validate import (
    MAX_COORDINATE_M,
    check_las_file,
    check_las_header,
    check_point_bounds,
    check_points,
    las_decode_error,
    read_las,
)

#: LAS point formats that carry GPS time (4, 5, 9, 10 add wave packets, ignored here)
GPS_TIME_FORMATS = (1, 3, 4, 5, 6, 7, 8, 9, 10)
#: extra dimensions accepted as per-point time (seconds) in the other formats
EXTRA_TIME_NAMES = ("gps_time", "time", "timestamp", "t")


def _time_extra_dim(las) -> str | None:  # type: ignore[no-untyped-def]
    """The name of an extra dimension holding per-point time, if any."""
    names = {n.lower(): n for n in las.point_format.extra_dimension_names}
    return next((names[n] for n in EXTRA_TIME_NAMES if n in names), None)


#: points per chunk of :class:`LasChunks` (bounds the reader's working memory: ~100 MB)
CHUNK_POINTS = 1 << 21


def _time_name(path: Path, las) -> str:  # type: ignore[no-untyped-def]
    """The point field holding GPS time (InputError when there is none); ``las`` is a
    ``LasData`` or a ``LasHeader``."""
    fmt = las.point_format.id
    time_name = "gps_time" if fmt in GPS_TIME_FORMATS else _time_extra_dim(las)
    if time_name is None:
        raise InputError(
            path,
            f"LAS point format {fmt} has no GPS time (need one of {GPS_TIME_FORMATS}, "
            f"or an extra dimension {' / '.join(EXTRA_TIME_NAMES)})",
        )
    return time_name


def _coordinates(
    points, scales: NDArray[np.float64], offsets: NDArray[np.float64], origin: NDArray[np.float64]
) -> NDArray[np.float64]:  # type: ignore[no-untyped-def]
    """(n, 3) float64 metres relative to ``origin`` from LAS scaled integers (exact to scale)."""
    xyz = np.empty((len(points), 3), dtype=np.float64)
    for k, name in enumerate(("X", "Y", "Z")):
        raw = np.asarray(points[name], dtype=np.float64)
        xyz[:, k] = raw * scales[k] + (offsets[k] - origin[k])
    return xyz


def _times(path: Path, points, name: str) -> NDArray[np.float64]:  # type: ignore[no-untyped-def]
    gps_time = np.asarray(points[name], dtype=np.float64)
    if not np.all(np.isfinite(gps_time)):
        raise InputError(path, "GPS time holds NaN or inf")
    return gps_time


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
    time_name = _time_name(path, las)
    scales = np.asarray(las.header.scales, dtype=np.float64)
    offsets = np.asarray(las.header.offsets, dtype=np.float64)
    origin = offsets.copy() if origin is None else np.asarray(origin, dtype=np.float64)
    xyz = _coordinates(las.points, scales, offsets, origin)
    check_points(path, xyz, origin)
    return xyz, _times(path, las.points, time_name), origin


class LasChunks:
    """A LAS/LAZ file read in chunks of points: the same numbers as :func:`read_points`, in
    file order, with at most ``chunk_points`` points decoded at a time.

    The header is read and checked on construction (the InputErrors of :func:`read_points`
    that need no point); each iteration opens the file again and yields ``(xyz (n, 3),
    gps_time (n,))`` float64 chunks, ``xyz`` relative to ``origin``. The checks of the points
    themselves (:func:`treeloc.io.validate.check_points`, finite times, a file that does not end
    early) are made over the whole file: once a chunk fails one, no further chunk is yielded,
    the rest is read, and the InputError is raised at the end (the one :func:`read_points`
    raises). LAZ is decoded by lazrs (in parallel over the file's LAZ chunks where the parallel
    backend is installed); in the layered point formats (6-10) only the coordinates and the
    time are decompressed.

    Parameters
    ----------
    path : the file.
    origin : (3,) offset to subtract; default: the file's own LAS offset.
    chunk_points : points per chunk.
    """

    def __init__(
        self,
        path: str | Path,
        origin: NDArray[np.float64] | None = None,
        chunk_points: int = CHUNK_POINTS,
    ) -> None:
        import laspy

        self.path = Path(path)
        if not self.path.is_file():
            raise InputError(
                self.path, "is a folder, not a file" if self.path.is_dir() else "no such file"
            )
        header = check_las_file(self.path)
        self._header = header
        self.n_points = int(header.point_count)
        self.time_name = _time_name(self.path, header)
        if self.n_points == 0:
            raise InputError(self.path, "holds no points")
        self.scales = np.asarray(header.scales, dtype=np.float64)
        self.offsets = np.asarray(header.offsets, dtype=np.float64)
        check_las_header(self.path, self.scales, self.offsets)
        self.origin = (
            self.offsets.copy() if origin is None else np.asarray(origin, dtype=np.float64)
        )
        self.chunk_points = int(chunk_points)
        sel = laspy.DecompressionSelection
        self._selection = sel.XY_RETURNS_CHANNEL | sel.Z | sel.GPS_TIME
        if self.time_name in header.point_format.extra_dimension_names:
            self._selection |= sel.ALL_EXTRA_BYTES

    def __len__(self) -> int:
        """Number of chunks."""
        return -(-self.n_points // self.chunk_points)

    def __iter__(self) -> Iterator[tuple[NDArray[np.float64], NDArray[np.float64]]]:
        import laspy

        try:
            reader = laspy.open(self.path, decompression_selection=self._selection)
        except Exception as exc:  # noqa: BLE001  (checked on construction; changed since?)
            raise las_decode_error(self.path, self._header, exc) from None
        from treeloc.io._las_kernels import scaled_coordinates

        shift = self.offsets - self.origin
        lo = np.full(3, np.inf)
        hi = np.full(3, -np.inf)
        n_read = 0
        finite = True  # coordinates so far
        bad_time = False
        with reader:
            chunks = reader.chunk_iterator(self.chunk_points)
            while n_read < self.n_points:
                try:
                    points = next(chunks)
                except StopIteration:
                    break
                except Exception as exc:  # noqa: BLE001  (a truncated or corrupt chunk)
                    raise las_decode_error(self.path, self._header, exc) from None
                if len(points) == 0:
                    break
                n_read += len(points)
                xyz, c_lo, c_hi = scaled_coordinates(
                    points["X"], points["Y"], points["Z"], self.scales, shift
                )  # _coordinates and point_bounds in one pass (LAS integers: always finite)
                finite = finite and bool(np.all(np.isfinite(c_lo) & np.isfinite(c_hi)))
                lo = np.fmin(lo, c_lo + self.origin)
                hi = np.fmax(hi, c_hi + self.origin)
                gps_time = np.asarray(points[self.time_name], dtype=np.float64)
                bad_time = bad_time or not bool(np.all(np.isfinite(gps_time)))
                if finite and not bad_time and _plausible(lo, hi):
                    yield xyz, gps_time
        if n_read < self.n_points:
            raise las_decode_error(self.path, self._header, None)
        # The errors of read_points, in its order.
        check_point_bounds(self.path, lo if finite else np.full(3, np.nan), hi, n_read)
        if bad_time:
            raise InputError(self.path, "GPS time holds NaN or inf")


def _plausible(lo: NDArray[np.float64], hi: NDArray[np.float64]) -> bool:
    """Finite bounds that :func:`treeloc.io.validate.check_point_bounds` can pass (spread
    aside: points all at one spot are harmless to process until the end says so)."""
    return max(float(np.abs(lo).max()), float(np.abs(hi).max())) <= MAX_COORDINATE_M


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
