"""Provenance of every output: treeloc version, config, inputs with SHA-256, seeds.

A map stores it in its ``metadata`` table; every other output FILE gets it in
``FILE.run.json`` beside it, written together with FILE (all or none).
"""

from __future__ import annotations

import hashlib
import json
import threading
import time
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from treeloc import __version__

__all__ = ["checksums_in_background", "file_checksum", "run_record", "with_provenance"]

#: checksums computed so far, by (resolved path, size, modification time in ns): a file that
#: has changed since is read again
_CHECKSUMS: dict[tuple[str, int, int], str] = {}
_CHECKSUMS_LOCK = threading.Lock()


def _identity(path: Path) -> tuple[str, int, int]:
    st = path.stat()
    return str(path.resolve()), st.st_size, st.st_mtime_ns


def file_checksum(path: str | Path) -> str:
    """SHA-256 of a file, hex (remembered while the file's size and modification time stay)."""
    path = Path(path)
    key = _identity(path)
    with _CHECKSUMS_LOCK:
        known = _CHECKSUMS.get(key)
    if known is not None:
        return known
    h = hashlib.sha256()
    with path.open("rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    digest = h.hexdigest()
    with _CHECKSUMS_LOCK:
        _CHECKSUMS[key] = digest
    return digest


def checksums_in_background(paths: Iterable[str | Path]) -> threading.Thread:
    """Start computing the checksums of ``paths`` (files) in a thread (hashlib works without
    the GIL), for :func:`file_checksum` to find later: e.g. while the last row passes of a map
    are mapped. Join the thread before relying on it; a file it cannot read is left to the
    caller's own call, which reports it."""

    files = list(paths)

    def work() -> None:
        for p in files:
            try:
                file_checksum(p)
            except OSError:
                pass

    thread = threading.Thread(target=work, name="treeloc-checksums", daemon=True)
    thread.start()
    return thread


def _inputs(paths: Iterable[str | Path]) -> list[dict[str, Any]]:
    out: list[dict[str, Any]] = []
    for p in paths:
        p = Path(p)
        if p.is_dir():
            files = sorted(q for q in p.rglob("*") if q.is_file())
            out.extend({"path": str(q), "sha256": file_checksum(q)} for q in files)
        elif p.is_file():
            out.append({"path": str(p), "sha256": file_checksum(p)})
    return out


def run_record(
    command: str,
    config: Mapping[str, Any] | None = None,
    inputs: Iterable[str | Path] = (),
    seeds: Mapping[str, Any] | None = None,
    **extra: Any,
) -> dict[str, Any]:
    """The provenance of one run: what made an output, from what.

    Parameters
    ----------
    command : e.g. ``"localise"``.
    config : the resolved config (JSON-serialisable).
    inputs : files (or folders: every file inside) read by the run; each gets its SHA-256.
    seeds : random seeds, for simulations and experiments.
    extra : further JSON-serialisable entries (options of the run).
    """
    record: dict[str, Any] = {
        "treeloc_version": __version__,
        "command": command,
        "created_unix": time.time(),
        "inputs": _inputs(inputs),
    }
    if config is not None:
        record["config"] = dict(config)
    if seeds is not None:
        record["seeds"] = dict(seeds)
    record.update(extra)
    return json.loads(json.dumps(record, default=str))


def with_provenance(
    outputs: Sequence[tuple[str | Path, str | bytes]],
    record: Mapping[str, Any],
    overwrite: bool = False,
) -> list[tuple[Path, str | bytes]]:
    """Each ``(FILE, content)`` followed by ``(FILE.run.json, record)``, for
    :func:`treeloc.io.atomic.write_all` (all or none); an output streamed to stdout, a device or
    a pipe gets none. Every path is checked (an existing one needs ``overwrite``).

    ``record``: :func:`run_record`'s; each run.json also names its own ``output``.
    """
    from treeloc.io.atomic import with_run_json

    out: list[tuple[Path, str | bytes]] = []
    for target, content in outputs:
        paths = with_run_json(target, overwrite)
        out.append((paths[0], content))
        if len(paths) == 2:
            out.append((paths[1], json.dumps({**record, "output": str(target)}, indent=1)))
    return out
