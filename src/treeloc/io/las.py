"""LAS/LAZ points with GPS time (laspy + lazrs).

Reading removes the coordinate offset in float64 *before* anything else touches the numbers:
LAS stores scaled integers, so ``X * scale + (offset - origin)`` is exact to the scale.
"""

from __future__ import annotations

import contextlib
import mmap
import os
import queue
import struct
import subprocess
import threading
from collections.abc import Generator, Iterator
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from treeloc.errors import InputError
from treeloc.io import _laz_child
from treeloc.io._laz_child import CHUNK_POINTS, DECODE_AHEAD_CHUNKS, MAP_POPULATE, RING_SLOTS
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


#: how a :class:`LazDecoder` decodes: in a child process where it can (Linux), else a thread
DECODER_BACKENDS = ("auto", "process", "thread")


def _selection(header):  # type: ignore[no-untyped-def]
    """What laspy's LAZ reader decompresses: coordinates and time (layered formats 6-10)."""
    import laspy

    sel = laspy.DecompressionSelection
    selection = sel.XY_RETURNS_CHANNEL | sel.Z | sel.GPS_TIME
    if _time_name(Path(), header) in header.point_format.extra_dimension_names:
        selection |= sel.ALL_EXTRA_BYTES
    return selection


class LazDecoder:
    """A LAZ file's point records, decoded chunk by chunk ahead of their use, while the process
    that made the decoder goes on: importing, reading the trajectory, processing the passes
    already read.

    lazrs decodes in parallel over the LAZ chunks but holds the GIL while it does, so a decoding
    *thread* would stop every other thread of the process. The decoding is therefore done by a
    child process (``backend`` "process", the default on Linux: :mod:`treeloc.io._laz_child`,
    perhaps started by :func:`treeloc.io._laz_child.prelaunched` before this process imported
    laspy) into a ring of :data:`~treeloc.io._laz_child.RING_SLOTS` slots of shared memory (a
    memfd), each reused once its chunk has been handed on; elsewhere, or if the child cannot
    start, by a thread (``backend`` "thread"). The records are those of laspy's chunk iterator
    in the fields treeloc reads (coordinates, time: the layout's selection), in the same chunks
    (``chunk_points`` points each, the last one the rest); a decoding error comes out, in its
    place, as the exception raised by the iteration. A chunk's records are valid until the next
    one is asked for (copy what is kept).

    Construct with :meth:`start`, which gives None for a file it cannot read this way (not LAZ,
    no usable chunk table, a damaged header): :class:`LasChunks` then reads it with laspy, and
    reports any problem as before. Iterate once; :meth:`close` stops the decoding early.
    """

    def __init__(self, path: Path, header: Any, chunk_points: int, backend: str = "auto") -> None:
        from laspy.point.record import PackedPointRecord, ScaleAwarePointRecord

        if backend not in DECODER_BACKENDS:
            raise ValueError(f"backend must be one of {DECODER_BACKENDS}")
        self.path = Path(path)
        self.chunk_points = int(chunk_points)
        self.n_points = int(header.point_count)
        self._item = int(header.point_format.size)
        self._header = header
        self._records = (PackedPointRecord, ScaleAwarePointRecord)
        self._stop = threading.Event()
        self._child: _laz_child.Launch | None = None
        self._thread: threading.Thread | None = None
        if backend != "thread" and hasattr(os, "memfd_create"):
            self._child = _laz_child.adopt(self.path, self.chunk_points)
            try:
                if self._child is None:
                    self._child = _laz_child.Launch(self.path, self.chunk_points)
                n_points, item, self._slot_bytes = self._child.layout()
                self._check_layout(n_points, item)
                self._shared = mmap.mmap(self._child.memfd, RING_SLOTS * self._slot_bytes)
            except (OSError, EOFError):  # no child here: a thread decodes
                self._close_child()
                if backend == "process":
                    raise
            except BaseException:  # not LAZ as the child reads it (ValueError), or stopped
                self._close_child()
                raise
        if self._child is None:
            if backend == "process":
                raise ValueError("no child process can decode here (needs os.memfd_create)")
            self._layout = _laz_child.read_layout(self.path)
            self._check_layout(self._layout.n_points, self._layout.item)
            self._queue: queue.Queue[Any] = queue.Queue(maxsize=DECODE_AHEAD_CHUNKS)
            self._thread = threading.Thread(target=self._run, name="treeloc-laz", daemon=True)
            self._thread.start()

    def _check_layout(self, n_points: int, item: int) -> None:
        """The layout read without laspy is the header's (ValueError otherwise)."""
        if (n_points, item) != (self.n_points, self._item):
            raise ValueError("the LAZ layout does not match the header")

    def _close_child(self) -> None:
        if self._child is not None:
            self._child.close()
            self._child = None

    @classmethod
    def start(
        cls, path: str | Path, chunk_points: int = CHUNK_POINTS, backend: str = "auto"
    ) -> LazDecoder | None:
        """A decoder of ``path`` at work, or None if it cannot read it (never raises)."""
        path = Path(path)
        if path.suffix.lower() != ".laz":
            return None
        try:
            import laspy

            with laspy.open(path) as reader:
                header = reader.header
            if not header.are_points_compressed:
                return None
            return cls(path, header, chunk_points, backend)
        except Exception:  # noqa: BLE001  (LasChunks reads it with laspy and says what is wrong)
            return None

    @property
    def backend(self) -> str:
        """Where the decoding runs: "process" or "thread"."""
        return "process" if self._child is not None else "thread"

    def __len__(self) -> int:
        return -(-self.n_points // self.chunk_points)

    def alive(self) -> bool:
        """Whether the decoding child process or thread is still running."""
        if self._child is not None:
            return bool(self._child.child.poll() is None)
        return self._thread is not None and self._thread.is_alive()

    def join(self, timeout: float) -> None:
        """Wait up to ``timeout`` s for the decoding child or thread to end."""
        if self._child is not None:
            with contextlib.suppress(subprocess.TimeoutExpired):
                self._child.child.wait(timeout)
        elif self._thread is not None:
            self._thread.join(timeout)

    # -- the child process ------------------------------------------------------------------

    def _child_chunks(self, child: _laz_child.Launch) -> Iterator[Any]:
        buf = np.frombuffer(self._shared, dtype=np.uint8)
        item = self._item
        for k in range(len(self)):
            if k > 0 and k - 1 + RING_SLOTS < len(self):  # a later chunk goes into its slot
                os.write(child.free_w, b"\0")  # the previous chunk is handed on: its slot is free
            (got,) = struct.unpack("<q", _laz_child.read_exact(child.done_r, 8))
            if got < 0:
                yield RuntimeError(_laz_child.read_message(child.done_r))
                return
            if got != k:
                yield RuntimeError(f"the decoding process sent chunk {got}, not {k}")
                return
            need = min(self.chunk_points, self.n_points - k * self.chunk_points)
            at = (k % RING_SLOTS) * self._slot_bytes
            yield buf[at : at + need * item]
        child.child.wait()  # its CPU seconds are the parent's children's; no zombie

    # -- the thread -------------------------------------------------------------------------

    def _put(self, item: Any) -> bool:
        while not self._stop.is_set():
            try:
                self._queue.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def _run(self) -> None:
        import lazrs

        layout, item = self._layout, self._item
        table = layout.table
        selection = lazrs.DecompressionSelection(layout.selection)
        try:
            with self.path.open("rb") as fh:
                fh.seek(layout.start)
                pending = np.empty(0, np.uint8)  # decoded records past the last chunk handed on
                for need, carried, i, j in layout.chunk_plan(self.chunk_points):
                    compressed = bytearray(sum(b for _, b in table[i:j]))
                    if fh.readinto(compressed) != len(compressed):
                        raise EOFError("the compressed point data ends early")
                    buf = np.empty((carried + sum(c for c, _ in table[i:j])) * item, np.uint8)
                    buf[: pending.size] = pending
                    if j > i:
                        lazrs.decompress_points_with_chunk_table(
                            compressed, layout.vlr, buf[pending.size :], table[i:j], selection
                        )
                    del compressed
                    pending = buf[need * item :].copy()
                    if not self._put(buf[: need * item]):
                        return
        except Exception as exc:  # noqa: BLE001  (raised by the iteration, in its place)
            self._put(exc)

    def _thread_chunks(self) -> Iterator[Any]:
        for _ in range(len(self)):
            yield self._queue.get()

    # -- both -------------------------------------------------------------------------------

    def __iter__(self) -> Iterator[Any]:
        """The chunks' point records (laspy ``ScaleAwarePointRecord``), in file order."""
        packed, scale_aware = self._records
        fmt = self._header.point_format
        child = self._child
        chunks = self._child_chunks(child) if child is not None else self._thread_chunks()
        try:
            for got in chunks:
                if isinstance(got, BaseException):
                    raise got
                r = packed.from_buffer(got, fmt)
                yield scale_aware(
                    r.array, r.point_format, self._header.scales, self._header.offsets
                )
        finally:
            self.close()

    def close(self) -> None:
        """Stop the decoding (the thread at its next chunk; the child at once) and drop what
        it decoded."""
        self._stop.set()
        if self._child is not None:
            self._child.close()  # stays: the backend is still "process"
            return
        try:
            while True:
                self._queue.get_nowait()
        except queue.Empty:
            pass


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
        decoder: LazDecoder | None = None,
    ) -> None:
        self.path = Path(path)
        self._decoder = decoder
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
        self._selection = _selection(header)
        #: per-axis (min, max) of the chunk last yielded (relative to ``origin``)
        self.chunk_bounds: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None

    def __len__(self) -> int:
        """Number of chunks."""
        return -(-self.n_points // self.chunk_points)

    def _point_chunks(self) -> Generator[Any, None, None]:
        """The point records chunk by chunk: from a :class:`LazDecoder` (the one given on
        construction, on the first iteration) where it can, else laspy's chunk iterator."""
        decoder, self._decoder = self._decoder, None
        if decoder is not None and decoder.chunk_points != self.chunk_points:
            decoder.close()
            decoder = None
        decoder = decoder or LazDecoder.start(self.path, self.chunk_points)
        if decoder is not None:
            yield from decoder
            return
        import laspy

        with laspy.open(self.path, decompression_selection=self._selection) as reader:
            yield from reader.chunk_iterator(self.chunk_points)

    def close(self) -> None:
        """Stop a decoder given on construction that no iteration has used."""
        if getattr(self, "_decoder", None) is not None:
            self._decoder.close()  # type: ignore[union-attr]
            self._decoder = None

    def __del__(self) -> None:
        self.close()  # a stream opened and dropped unread leaves no thread decoding

    def __iter__(self) -> Iterator[tuple[NDArray[np.float64], NDArray[np.float64]]]:
        from treeloc.io._las_kernels import scaled_coordinates

        shift = self.offsets - self.origin
        lo = np.full(3, np.inf)
        hi = np.full(3, -np.inf)
        n_read = 0
        finite = True  # coordinates so far
        bad_time = False
        chunks = self._point_chunks()
        try:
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
                xyz, gps_time = chunk_arrays(len(points))
                c_lo, c_hi = scaled_coordinates(
                    points["X"], points["Y"], points["Z"], self.scales, shift, xyz
                )  # _coordinates and point_bounds in one pass (LAS integers: always finite)
                finite = finite and bool(np.all(np.isfinite(c_lo) & np.isfinite(c_hi)))
                lo = np.fmin(lo, c_lo + self.origin)
                hi = np.fmax(hi, c_hi + self.origin)
                # a copy: a decoder's records are valid until the next chunk is asked for
                np.copyto(gps_time, points[self.time_name], casting="unsafe")
                bad_time = bad_time or not bool(np.all(np.isfinite(gps_time)))
                if finite and not bad_time and _plausible(lo, hi):
                    self.chunk_bounds = (c_lo, c_hi)
                    yield xyz, gps_time
        finally:
            chunks.close()
        if n_read < self.n_points:
            raise las_decode_error(self.path, self._header, None)
        # The errors of read_points, in its order.
        check_point_bounds(self.path, lo if finite else np.full(3, np.nan), hi, n_read)
        if bad_time:
            raise InputError(self.path, "GPS time holds NaN or inf")


def chunk_arrays(n: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Empty ``xyz (n, 3)`` and ``gps_time (n,)`` float64 arrays for a chunk of ``n`` points, in
    one block of memory whose pages the kernel maps at once (``MAP_POPULATE``), where it can.

    A chunk's arrays (~64 MB at :data:`CHUNK_POINTS`) are above malloc's mmap threshold, so
    each chunk is fresh memory, and touching it page by page costs a page fault per 4 KiB: on
    the 2-core benchmark machine ~3x the CPU of mapping the same pages in one call (0.23 s
    against 0.08 s per 200 MB). The block is unmapped when the last view of it goes."""
    n_bytes = max(1, n) * 32
    try:
        block = mmap.mmap(-1, n_bytes, flags=mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS | MAP_POPULATE)
    except (OSError, AttributeError):  # no anonymous mmap here: ordinary memory
        flat = np.empty(max(1, n) * 4)
    else:
        flat = np.frombuffer(block, dtype=np.float64)
    return flat[: 3 * n].reshape(n, 3), flat[3 * n : 4 * n]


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
