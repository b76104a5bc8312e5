"""The LAZ decoding child process of :class:`treeloc.io.las.LazDecoder` (``python -m``).

lazrs holds the GIL while it decodes, so a decoding thread stops every other thread of the
process; a child process decodes while the parent's threads work. The child gets its job as
a pickled dict on stdin (from the parent, never from a user) and decodes the file's records
chunk by chunk into the slots of a shared memory file (a memfd): chunk ``k`` into slot
``k % slots``, reusing a slot once the parent has released it (one byte on ``free_fd``). After
each chunk it writes ``k`` (8 bytes, little-endian) on ``done_fd``; on an error ``-1``, the
message's length and the message (UTF-8). It exits when done, on an error, or when the parent
closes its pipes (or dies). It imports lazrs only: no numpy, no treeloc stage.
"""

from __future__ import annotations

import mmap
import os
import pickle
import signal
import struct
import sys
from typing import Any

#: the parent's pipes say when to stop; Ctrl-C (sent to the whole process group) is its own
INTERRUPT_SIGNALS = (signal.SIGINT,)


def _read_exact(fd: int, n: int) -> bytes:
    out = b""
    while len(out) < n:
        got = os.read(fd, n - len(out))
        if not got:
            raise EOFError
        out += got
    return out


def decode(job: dict[str, Any]) -> None:
    """Decode the job's chunks into its slots (see the module's docstring)."""
    import lazrs

    item, chunk_points, n_points = job["item"], job["chunk_points"], job["n_points"]
    table: list[tuple[int, int]] = job["table"]
    slots, slot_bytes = job["slots"], job["slot_bytes"]
    selection = lazrs.DecompressionSelection(job["selection"])
    shared = mmap.mmap(job["memfd"], slots * slot_bytes)
    view = memoryview(shared)
    done_fd, free_fd = job["done_fd"], job["free_fd"]
    n_chunks = -(-n_points // chunk_points)
    with open(job["path"], "rb") as fh:
        fh.seek(job["start"])
        # Records decoded past the chunk last handed on: the tail of the previous slot (a slot
        # holds a chunk and up to one LAZ chunk more).
        pending = view[0:0]
        i = 0  # next LAZ chunk
        for k in range(n_chunks):
            if k >= slots:
                _read_exact(free_fd, 1)  # the parent released the slot's previous chunk
            need = min(chunk_points, n_points - k * chunk_points)
            got, j = len(pending) // item, i
            while got < need:
                got += table[j][0]
                j += 1
            at = (k % slots) * slot_bytes
            if got * item > slot_bytes:
                raise ValueError("a LAZ chunk is larger than the decoder's slots")
            view[at : at + len(pending)] = pending
            if j > i:
                size = sum(b for _, b in table[i:j])
                compressed = fh.read(size)
                if len(compressed) != size:
                    raise EOFError("the compressed point data ends early")
                out = view[at + len(pending) : at + got * item]
                lazrs.decompress_points_with_chunk_table(
                    compressed, job["vlr"], out, table[i:j], selection
                )
                out.release()
            pending.release()
            pending = view[at + need * item : at + got * item]
            i = j
            os.write(done_fd, struct.pack("<q", k))


def main() -> None:
    for sig in INTERRUPT_SIGNALS:
        signal.signal(sig, signal.SIG_IGN)
    job = pickle.load(sys.stdin.buffer)
    try:
        decode(job)
    except (EOFError, BrokenPipeError) as exc:
        if not isinstance(exc, EOFError) or str(exc):
            _report(job["done_fd"], str(exc) or type(exc).__name__)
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
