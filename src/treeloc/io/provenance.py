"""Provenance of every output: treeloc version, config, inputs with SHA-256, seeds.

A map stores it in its ``metadata`` table; every other output FILE gets it in
``FILE.run.json`` beside it, written together with FILE (all or none).
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from treeloc import __version__

__all__ = ["file_checksum", "run_record", "with_provenance"]


def file_checksum(path: str | Path) -> str:
    """SHA-256 of a file, hex."""
    h = hashlib.sha256()
    with Path(path).open("rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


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
