"""Input checksums: remembered while a file stays as it was, computed ahead in a thread."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import treeloc.io.provenance as provenance
from treeloc.io.provenance import checksums_in_background, file_checksum


def test_a_checksum_is_the_files_sha256_and_follows_its_changes(tmp_path: Path) -> None:
    f = tmp_path / "points.laz"
    f.write_bytes(b"a" * 3_000_000)
    assert file_checksum(f) == hashlib.sha256(f.read_bytes()).hexdigest()
    f.write_bytes(b"b" * 3_000_000)  # same size: the modification time tells
    st = f.stat()
    os.utime(f, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000))
    assert file_checksum(f) == hashlib.sha256(b"b" * 3_000_000).hexdigest()


def test_checksums_computed_in_background_are_found_later(tmp_path: Path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    files = [tmp_path / f"f{k}" for k in range(3)]
    for k, f in enumerate(files):
        f.write_bytes(bytes([k]) * 100_000)
    checksums_in_background([*files, tmp_path / "missing"]).join()  # a missing file: no error
    opened = []
    real_open = Path.open

    def spy(self: Path, *args, **kwargs):  # type: ignore[no-untyped-def]
        opened.append(self)
        return real_open(self, *args, **kwargs)

    monkeypatch.setattr(Path, "open", spy)
    assert [file_checksum(f) for f in files] == [
        hashlib.sha256(bytes([k]) * 100_000).hexdigest() for k in range(3)
    ]
    assert opened == []  # all found, none read again
    assert len(provenance._CHECKSUMS) >= 3
