"""The LAZ decoding child process of :class:`treeloc.io.las.LazDecoder`: both ends.

lazrs holds the GIL while it decodes, so a decoding thread stops every other thread of the
process; a child process (``python -m treeloc.io._laz_child``) decodes while the parent's
threads work. This module imports the standard library only (and lazrs in the child), so that
a command can start the child before it imports numpy, laspy or numba: ``treeloc map`` runs
in :func:`prelaunched`, and the file is being decoded while the parent imports and reads
the trajectory (:meth:`treeloc.io.las.LazDecoder.start` then adopts the child).

The protocol. The parent creates an empty shared memory file (a memfd) and two pipes, and
sends the child a pickled dict on stdin (from the parent, never from a user): the path, the
points per chunk, the number of slots. The child reads the file's layout itself
(:func:`read_layout`: LAS header, LASzip VLR, chunk table), sizes the memfd to ``slots``
slots of ``slot_bytes`` and writes ``n_points``, ``item``, ``slot_bytes`` (3 x 8 bytes,
little-endian) on ``done_fd``. It then decodes chunk ``k`` into slot ``k % slots``, reusing a
slot once the parent has released it (one byte on ``free_fd``), and writes ``k`` (8 bytes)
after each chunk. On an error it writes ``-1``, the message's length and the message (UTF-8).
It exits when done, on an error, or when the parent closes its pipes (or dies).
"""

from __future__ import annotations

import contextlib
import mmap
import os
import pickle
import signal
import struct
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

#: points per chunk of :class:`treeloc.io.las.LasChunks` (bounds the reader's working memory:
#: ~100 MB)
CHUNK_POINTS = 1 << 21
#: chunks of :data:`CHUNK_POINTS` points a decoder decodes ahead of their use: the child's ring
#: is this + 1 slots of ~65 MB. A chunk is copied out of its slot at once, so one ahead keeps
#: the decoding going; each slot more is ~16,000 first touches of fresh shared memory (page
#: faults) on the decoding's critical path: on the full map survey, 2 ahead took ~0.07 s
#: longer than 1, and 4 ahead ~0.6 CPU s more than 2
DECODE_AHEAD_CHUNKS = 1
#: slots of the child's ring: the chunks decoded ahead and the one handed on
RING_SLOTS = DECODE_AHEAD_CHUNKS + 1
#: threads of lazrs's pool (rayon) in the child: the decoding keeps one core, the parent's
#: mapping the others (see :attr:`treeloc.io.stream.FileStream.decoding_cores`); a pool of two
#: decoded the same records for ~0.3 CPU s more on the full map survey, and took the core the
#: parent needed to import the pipeline and read the trajectory
DECODE_THREADS = 1
#: mmap's flag that maps a mapping's pages at once (Linux), else nothing: the first touch of a
#: page costs a fault each, ~3x the CPU here (0.23 against 0.08 s per 200 MB)
MAP_POPULATE = getattr(mmap, "MAP_POPULATE", 0)
#: the LASzip VLR (user id, record id)
LASZIP_VLR = (b"laszip encoded", 22204)
#: bytes per point record of each LAS point format without extra bytes
STANDARD_SIZES = {0: 20, 1: 28, 2: 26, 3: 34, 4: 57, 5: 63, 6: 30, 7: 36, 8: 38, 9: 59, 10: 67}
#: the parent's pipes say when to stop; Ctrl-C (sent to the whole process group) is its own
INTERRUPT_SIGNALS = (signal.SIGINT,)
_HEADER = struct.Struct("<4s20xBB64x4xHIIBHI")  # signature .. legacy point count
_VLR = struct.Struct("<2x16sHH32x")


@dataclass(frozen=True)
class LazLayout:
    """Where a LAZ file's compressed points are: ``start`` (the first chunk's offset), the
    LASzip VLR's data, the chunk table ``[(points, bytes)]``, the record size ``item``, the
    number of points and the decompression ``selection`` (lazrs flags)."""

    start: int
    vlr: bytes
    table: list[tuple[int, int]]
    item: int
    n_points: int
    selection: int

    def chunk_plan(self, chunk_points: int) -> Iterator[tuple[int, int, int, int]]:
        """How each chunk of ``chunk_points`` points (the last one the rest) is made:
        ``(need, carried, i, j)``, its points, the records carried over from the previous
        chunk's last LAZ chunk (decoded past it), and the LAZ chunks ``table[i:j]`` to decode
        after them (``carried`` + their points >= ``need``; the excess is carried on)."""
        carried, i = 0, 0
        for k in range(-(-self.n_points // chunk_points)):
            need = min(chunk_points, self.n_points - k * chunk_points)
            got, j = carried, i
            while got < need:
                got += self.table[j][0]
                j += 1
            yield need, carried, i, j
            carried, i = got - need, j

    def slot_bytes(self, chunk_points: int) -> int:
        """Bytes of a slot: a chunk (at most the file's points) and the rest of its last LAZ
        chunk (decoded in place, the start of the next chunk)."""
        return (min(chunk_points, self.n_points) + max(c for c, _ in self.table)) * self.item


def read_layout(path: str | Path) -> LazLayout:
    """The :class:`LazLayout` of a LAZ file (ValueError if it cannot be decoded this way:
    not LAZ, no LASzip VLR, no usable chunk table; laspy then says what is wrong).

    The selection is what treeloc reads: the coordinates and the time, and the extra bytes
    where the records have any (a time may be one of them); the other fields stay zero."""
    import lazrs

    try:
        with open(path, "rb") as fh:
            head = fh.read(375)
            if len(head) < _HEADER.size:
                raise ValueError("too short for a LAS header")
            sig, major, minor, header_size, offset, n_vlrs, fmt, item, n_points = (
                _HEADER.unpack_from(head)
            )
            if sig != b"LASF" or not fmt & 0x80:
                raise ValueError("not a LAZ file")
            fmt &= 0x3F
            if (major, minor) >= (1, 4) and len(head) >= 255:
                n_points = struct.unpack_from("<Q", head, 247)[0] or n_points
            fh.seek(header_size)
            vlr = None
            for _ in range(n_vlrs):
                user, record, length = _VLR.unpack(fh.read(_VLR.size))
                data = fh.read(length)
                if (user.rstrip(b"\0"), record) == LASZIP_VLR:
                    vlr = data
            if vlr is None or fmt not in STANDARD_SIZES or n_points <= 0:
                raise ValueError("no LASzip VLR, an unknown point format, or no points")
            laz = lazrs.LazVlr(vlr)
            if int(laz.item_size()) != item:
                raise ValueError("LAZ items do not match the point format")
            fh.seek(offset)
            table = [(int(c), int(b)) for c, b in lazrs.read_chunk_table(fh, laz)]
            start = fh.tell()
    except (lazrs.LazrsError, struct.error) as exc:  # a header or chunk table cut short
        raise ValueError(str(exc)) from None
    if not table:
        raise ValueError("no LAZ chunk")
    if not laz.uses_variable_size_chunks():  # a fixed size: the last chunk holds the rest
        table[-1] = (n_points - sum(c for c, _ in table[:-1]), table[-1][1])
    if any(c <= 0 or b <= 0 for c, b in table) or sum(c for c, _ in table) != n_points:
        raise ValueError("the LAZ chunk table does not add up to the header's points")
    selection = lazrs.SELECTIVE_DECOMPRESS_XY_RETURNS_CHANNEL | lazrs.SELECTIVE_DECOMPRESS_Z
    selection |= lazrs.SELECTIVE_DECOMPRESS_GPS_TIME
    if item > STANDARD_SIZES[fmt]:
        selection |= lazrs.SELECTIVE_DECOMPRESS_ALL_EXTRA_BYTES
    return LazLayout(start, vlr, table, item, n_points, int(selection))


# -- the parent's end ---------------------------------------------------------------------------


class Launch:
    """A child decoding ``path`` into a memfd: started at once, its layout read on demand."""

    def __init__(self, path: str | Path, chunk_points: int) -> None:
        self.path = str(Path(path).resolve())
        self.chunk_points = int(chunk_points)
        memfd = os.memfd_create("treeloc-laz")
        fds = [memfd]
        try:
            done_r, done_w = os.pipe()
            free_r, free_w = os.pipe()
            fds += [done_r, done_w, free_r, free_w]
            job = {
                "path": self.path,
                "chunk_points": self.chunk_points,
                "slots": RING_SLOTS,
                "memfd": memfd,
                "done_fd": done_w,
                "free_fd": free_r,
            }
            self.child = subprocess.Popen(
                [sys.executable, "-m", "treeloc.io._laz_child"],
                stdin=subprocess.PIPE,
                pass_fds=(memfd, done_w, free_r),
                close_fds=True,
                env={**os.environ, "RAYON_NUM_THREADS": str(DECODE_THREADS)},
            )
            assert self.child.stdin is not None
            self.child.stdin.write(pickle.dumps(job))
            self.child.stdin.close()
        except BaseException:
            for fd in fds:
                with contextlib.suppress(OSError):
                    os.close(fd)
            if getattr(self, "child", None) is not None:  # started, then gone (or stopped)
                self.child.kill()
                self.child.wait()
            raise
        os.close(done_w)
        os.close(free_r)
        self.memfd, self.done_r, self.free_w = memfd, done_r, free_w

    def layout(self) -> tuple[int, int, int]:
        """``(n_points, item, slot_bytes)`` as the child found them (waits for it; ValueError
        with the child's message if it cannot decode the file)."""
        (first,) = struct.unpack("<q", read_exact(self.done_r, 8))
        if first < 0:
            raise ValueError(read_message(self.done_r))
        item, slot_bytes = struct.unpack("<qq", read_exact(self.done_r, 16))
        return first, item, slot_bytes

    def close(self) -> None:
        """Stop the child at once and free its pipes and memory."""
        for name in ("memfd", "done_r", "free_w"):
            fd = getattr(self, name, -1)
            setattr(self, name, -1)
            if fd >= 0:
                with contextlib.suppress(OSError):
                    os.close(fd)
        child = getattr(self, "child", None)
        if child is not None and child.poll() is None:
            child.kill()
            with contextlib.suppress(subprocess.TimeoutExpired):
                child.wait(5)

    def __del__(self) -> None:
        self.close()  # a child dropped unread does not decode on


_PRELAUNCHED: dict[tuple[str, int], Launch] = {}


def points_file(survey: str | Path, trajectory: str | Path | None = None) -> Path:
    """The points file a ``treeloc map`` of ``survey`` reads, as guessed before anything is
    imported: a folder's points.laz (points.las where only that is there), else the file
    named (with ``trajectory`` given, ``survey`` names its points)."""
    p = Path(survey)
    if trajectory is None and p.is_dir():
        laz = p / "points.laz"
        return p / "points.las" if not laz.is_file() and (p / "points.las").is_file() else laz
    return p


@contextlib.contextmanager
def prelaunched(survey: str | Path, trajectory: str | Path | None = None) -> Iterator[None]:
    """Within the block, a survey's points (a folder's ``points.laz``, or a ``.laz`` named
    directly) are being decoded by a child that a :class:`treeloc.io.las.LazDecoder` of the
    same file and chunks adopts; a child not adopted by the end of the block is stopped.

    A guess made before anything is imported: a survey whose points are elsewhere is read as
    ever. Nothing is started where it cannot help: not a ``.laz`` file, no memfd, a child
    already started for the file."""
    points = points_file(survey, trajectory)
    key = (str(points.resolve()), CHUNK_POINTS)
    started = False
    if points.suffix.lower() == ".laz" and hasattr(os, "memfd_create") and points.is_file():
        if key not in _PRELAUNCHED:
            with contextlib.suppress(OSError):
                _PRELAUNCHED[key] = Launch(points, CHUNK_POINTS)
                started = True
    try:
        yield
    finally:
        launch = _PRELAUNCHED.pop(key, None) if started else None
        if launch is not None:
            launch.close()


def adopt(path: str | Path, chunk_points: int) -> Launch | None:
    """The child :func:`prelaunched` started on ``path`` with ``chunk_points``, if any (taken:
    the caller owns it from now on)."""
    return _PRELAUNCHED.pop((str(Path(path).resolve()), int(chunk_points)), None)


def read_exact(fd: int, n: int) -> bytes:
    """``n`` bytes from a pipe (EOFError if it closes first)."""
    out = b""
    while len(out) < n:
        got = os.read(fd, n - len(out))
        if not got:
            raise EOFError("the decoding process ended early")
        out += got
    return out


def read_message(fd: int) -> str:
    """An error message after its ``-1``: its length, then UTF-8."""
    (n,) = struct.unpack("<q", read_exact(fd, 8))
    return read_exact(fd, n).decode("utf-8", "replace")


# -- the child's end ----------------------------------------------------------------------------


class _ParentGone(Exception):
    """The parent closed its pipes (it stopped the decoding, or died)."""


def decode(job: dict[str, Any]) -> None:
    """Read the file's layout, then decode its chunks into the job's slots (see the module's
    docstring)."""
    import lazrs

    done_fd, free_fd = job["done_fd"], job["free_fd"]
    chunk_points, slots = job["chunk_points"], job["slots"]
    layout = read_layout(job["path"])
    item, n_points, table = layout.item, layout.n_points, layout.table
    slot_bytes = layout.slot_bytes(chunk_points)
    os.ftruncate(job["memfd"], slots * slot_bytes)
    # The ring's pages mapped at once (where the kernel can): ~25% less CPU than a fault per
    # page at first touch, done before the parent needs the first chunk
    shared = mmap.mmap(job["memfd"], slots * slot_bytes, flags=mmap.MAP_SHARED | MAP_POPULATE)
    view = memoryview(shared)
    selection = lazrs.DecompressionSelection(layout.selection)
    os.write(done_fd, struct.pack("<qqq", n_points, item, slot_bytes))
    # The compressed bytes of a chunk, read into one buffer reused for every chunk (fresh
    # memory per chunk costs a page fault per 4 KiB, on the decoding's critical path).
    plan = list(layout.chunk_plan(chunk_points))
    largest = max((sum(b for _, b in table[i:j]) for _, _, i, j in plan), default=0)
    compressed_buffer = memoryview(bytearray(largest))
    with open(job["path"], "rb") as fh:
        fh.seek(layout.start)
        # Records decoded past the chunk last handed on: the tail of the previous slot (a slot
        # holds a chunk and up to one LAZ chunk more).
        pending = view[0:0]
        for k, (need, carried, i, j) in enumerate(plan):
            if k >= slots:  # the parent released the slot's previous chunk (or is gone)
                try:
                    read_exact(free_fd, 1)
                except EOFError:
                    raise _ParentGone from None
            got = carried + sum(c for c, _ in table[i:j])
            at = (k % slots) * slot_bytes
            view[at : at + len(pending)] = pending
            if j > i:
                size = sum(b for _, b in table[i:j])
                compressed = compressed_buffer[:size]
                if fh.readinto(compressed) != size:
                    raise EOFError("the compressed point data ends early")
                out = view[at + len(pending) : at + got * item]
                lazrs.decompress_points_with_chunk_table(
                    compressed, layout.vlr, out, table[i:j], selection
                )
                out.release()
                compressed.release()
            pending.release()
            pending = view[at + need * item : at + got * item]
            os.write(done_fd, struct.pack("<q", k))


def main() -> None:
    for sig in INTERRUPT_SIGNALS:
        signal.signal(sig, signal.SIG_IGN)
    job = pickle.load(sys.stdin.buffer)
    try:
        decode(job)
    except (_ParentGone, BrokenPipeError):
        pass
    except EOFError as exc:
        _report(job["done_fd"], str(exc))
    except BaseException as exc:  # noqa: BLE001  (reported to the parent, raised there)
        _report(job["done_fd"], f"{type(exc).__name__}: {exc}")
    os._exit(0)


def _report(fd: int, message: str) -> None:
    text = message.encode("utf-8", "replace")
    try:
        os.write(fd, struct.pack("<qq", -1, len(text)) + text)
    except OSError:
        pass  # the parent is gone


if __name__ == "__main__":
    main()
