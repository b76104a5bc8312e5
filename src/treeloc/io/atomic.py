"""The one atomic writer: outputs appear whole or not at all.

Every file treeloc writes goes through :func:`atomic_path` (or :func:`write_bytes`, built on
it): the content is written to a hidden temporary name beside the target and renamed onto the
target only when complete, so a failure or a kill never leaves half a file. Temporary names
start with ``.`` and contain ``.part-`` so a later run can recognise and remove leftovers.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from treeloc.errors import InputError, OutputExistsError

#: marker in every temporary file name (see :func:`remove_stale_parts`)
PART_MARKER = ".part-"


def check_output(target: str | Path, overwrite: bool) -> None:
    """Refuse an existing output (without ``overwrite``) or a missing output folder.

    Called before any long work, so a bad output path fails at once.
    """
    target = Path(target)
    if target.exists() and not overwrite:
        raise OutputExistsError(target)
    if not target.parent.exists():
        raise InputError(target.parent, "output folder does not exist")


@contextmanager
def atomic_path(target: str | Path, overwrite: bool = False) -> Iterator[Path]:
    """Yield a temporary path beside ``target``; rename it onto ``target`` on success only.

    The temporary path does not exist when yielded (writers that refuse existing files, such
    as GDAL's, can create it). Leftovers (the file, SQLite ``-journal``/``-wal``) are removed
    on failure.
    """
    target = Path(target)
    check_output(target, overwrite)
    fd, tmp_name = tempfile.mkstemp(
        prefix=f".{target.stem}{PART_MARKER}", suffix=target.suffix, dir=target.parent
    )
    os.close(fd)
    tmp = Path(tmp_name)
    tmp.unlink()
    try:
        yield tmp
        os.replace(tmp, target)
    finally:
        for leftover in (tmp, tmp.with_name(tmp.name + "-journal"), tmp.with_name(tmp.name + "-wal")):
            leftover.unlink(missing_ok=True)


def write_bytes(target: str | Path, data: bytes, overwrite: bool = True) -> None:
    """Write ``data`` to ``target`` atomically."""
    with atomic_path(target, overwrite) as tmp:
        tmp.write_bytes(data)


def write_text(target: str | Path, text: str, overwrite: bool = True) -> None:
    """Write UTF-8 ``text`` to ``target`` atomically."""
    write_bytes(target, text.encode("utf-8"), overwrite)
