"""The LAZ decoder (:class:`treeloc.io.las.LazDecoder`), in a child process and in a thread:
the records of laspy's chunk iterator, chunk for chunk; files it cannot read are left to
laspy; a damaged chunk is an error in its place; it stops when told, and when its parent dies."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import laspy
import numpy as np
import pytest

from treeloc.errors import InputError
from treeloc.io.las import LasChunks, LazDecoder, write_points

SEED = 7
N = 123_457  # three LAZ chunks of 50,000 points, the last one short


@pytest.fixture(scope="module")
def laz(tmp_path_factory: pytest.TempPathFactory) -> Path:
    rng = np.random.default_rng(SEED)
    path = tmp_path_factory.mktemp("laz") / "points.laz"
    xyz = rng.uniform(-50, 50, size=(N, 3))
    write_points(path, xyz, np.sort(rng.uniform(100.0, 200.0, N)), origin=np.array([5e5, 6e6, 0]))
    return path


def _laspy_chunks(path: Path, chunk_points: int) -> list[np.ndarray]:
    with laspy.open(path) as reader:
        return [c.array.copy() for c in reader.chunk_iterator(chunk_points)]


BACKENDS = ["process", "thread"]


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("chunk_points", [1_000, 49_999, 50_000, 77_777, 1 << 21])
def test_same_records_and_chunks_as_laspy(laz: Path, chunk_points: int, backend: str) -> None:
    decoder = LazDecoder.start(laz, chunk_points, backend)
    assert decoder is not None and decoder.backend == backend
    got = [r.array.copy() for r in decoder]  # a chunk's records are valid until the next one
    want = _laspy_chunks(laz, chunk_points)
    assert [len(g) for g in got] == [len(w) for w in want]
    for g, w in zip(got, want, strict=True):
        for name in ("X", "Y", "Z", "gps_time"):
            assert np.array_equal(g[name], w[name])


def test_las_chunks_give_the_same_numbers_with_and_without_the_thread(
    laz: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    origin = np.array([5e5, 6e6, 0.0])
    threaded = list(LasChunks(laz, origin, 30_000))
    monkeypatch.setattr(LazDecoder, "start", classmethod(lambda cls, *a, **k: None))
    plain = list(LasChunks(laz, origin, 30_000))
    assert len(threaded) == len(plain) == -(-N // 30_000)
    for (xa, ta), (xb, tb) in zip(threaded, plain, strict=True):
        assert np.array_equal(xa, xb) and np.array_equal(ta, tb)


def test_files_it_cannot_read_are_left_to_laspy(laz: Path, tmp_path: Path) -> None:
    las = tmp_path / "points.las"
    write_points(las, np.zeros((10, 3)), np.arange(10.0))
    assert LazDecoder.start(las) is None  # not compressed
    cut = tmp_path / "cut.laz"
    cut.write_bytes(laz.read_bytes()[: laz.stat().st_size // 2])  # no chunk table at the end
    assert LazDecoder.start(cut) is None
    with pytest.raises(InputError, match="truncated or incomplete"):
        list(LasChunks(cut, None, 30_000))
    assert LazDecoder.start(tmp_path / "missing.laz") is None


def test_a_damaged_chunk_is_an_input_error_in_its_place(laz: Path, tmp_path: Path) -> None:
    data = bytearray(laz.read_bytes())
    with laspy.open(laz) as reader:
        start = reader.header.offset_to_point_data
    middle = start + (len(data) - start) // 2
    data[middle : middle + 4096] = bytes(4096)  # zeros in the second LAZ chunk
    bad = tmp_path / "bad.laz"
    bad.write_bytes(bytes(data))
    chunks = LasChunks(bad, None, 50_000)
    got = []
    with pytest.raises(InputError, match="truncated or incomplete|not a readable"):
        for c in chunks:
            got.append(c)
    assert len(got) <= 1  # the first chunk, before the damage, may come out


@pytest.mark.parametrize("backend", BACKENDS)
def test_close_stops_the_decoding(laz: Path, backend: str) -> None:
    decoder = LazDecoder.start(laz, 1_000, backend)  # 124 chunks: more than it decodes ahead
    assert decoder is not None
    next(iter(decoder))
    decoder.close()
    deadline = time.monotonic() + 10
    while decoder.alive() and time.monotonic() < deadline:
        time.sleep(0.01)
    assert not decoder.alive()
    assert all(t.name != "treeloc-laz" or not t.is_alive() for t in threading.enumerate())


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_damaged_chunk_in_the_decoder_is_an_error_in_its_place(
    laz: Path, tmp_path: Path, backend: str
) -> None:
    data = bytearray(laz.read_bytes())
    with laspy.open(laz) as reader:
        start = reader.header.offset_to_point_data
    middle = start + (len(data) - start) // 2
    data[middle : middle + 4096] = bytes(4096)
    bad = tmp_path / "bad.laz"
    bad.write_bytes(bytes(data))
    decoder = LazDecoder.start(bad, 50_000, backend)
    assert decoder is not None
    got = 0
    with pytest.raises(Exception):  # noqa: B017, PT011  (lazrs's own error, wrapped by LasChunks)
        for _ in decoder:
            got += 1
    assert got <= 1
    decoder.join(10)
    assert not decoder.alive()


def test_the_decoding_process_ends_with_its_parent(laz: Path, tmp_path: Path) -> None:
    """A parent killed (SIGKILL) while its decoder waits for a free slot leaves no process."""
    code = (
        "import sys, time\n"
        "from treeloc.io.las import LazDecoder\n"
        f"d = LazDecoder.start({str(laz)!r}, 1_000, 'process')\n"
        "next(iter(d))\n"
        "print(d._child.child.pid, flush=True)\n"
        "time.sleep(60)\n"
    )
    parent = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert parent.stdout is not None
    with parent.stdout:
        child_pid = int(parent.stdout.readline())
    os.kill(parent.pid, signal.SIGKILL)
    parent.wait(10)
    deadline = time.monotonic() + 10
    while _running(child_pid) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not _running(child_pid)


def _running(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split()[2] != "Z"  # a zombie has ended (its parent, init, reaps)
    except FileNotFoundError:
        return False


def test_a_stream_dropped_unread_leaves_no_thread(laz: Path, tmp_path: Path) -> None:
    from treeloc.io.stream import open_stream
    from treeloc.io.trajectory import write_trajectory
    from treeloc.survey import Trajectory

    t = np.linspace(99.0, 201.0, 50)
    traj = Trajectory(t, np.column_stack([t - 150.0, t * 0, t * 0]), np.zeros((50, 3)))
    folder = tmp_path / "s"
    folder.mkdir()
    (folder / "points.laz").write_bytes(laz.read_bytes())
    write_trajectory(folder / "trajectory.csv", traj, np.array([5e5, 6e6, 0.0]))
    stream = open_stream(folder, chunk_points=1_000)  # more chunks than it decodes ahead
    decoder = stream._las._decoder  # type: ignore[union-attr]
    assert decoder is not None and decoder.alive()
    del stream
    decoder.join(timeout=10)
    assert not decoder.alive()


def test_the_childs_layout_is_laspys(laz: Path, tmp_path: Path) -> None:
    """The layout the child reads by itself (no laspy, no numpy) is the one laspy and lazrs
    read: where the chunks start, the chunk table, the record size, the points."""
    import lazrs

    from treeloc.io._laz_child import read_layout

    for fmt, extra in ((6, None), (1, None), (3, {"intensity_m": np.arange(N, dtype=np.float32)})):
        path = tmp_path / f"f{fmt}.laz"
        rng = np.random.default_rng(fmt)
        xyz = rng.uniform(-50, 50, size=(N, 3))
        write_points(path, xyz, np.sort(rng.uniform(0, 9, N)), extra=extra, point_format=fmt)
        layout = read_layout(path)
        with laspy.open(path) as reader:
            header = reader.header
        vlr = header.vlrs[header.vlrs.index("LasZipVlr")].record_data
        laz_vlr = lazrs.LazVlr(vlr)
        with path.open("rb") as fh:
            fh.seek(header.offset_to_point_data)
            table = [(int(c), int(b)) for c, b in lazrs.read_chunk_table(fh, laz_vlr)]
            start = fh.tell()
        assert (layout.n_points, layout.item) == (header.point_count, header.point_format.size)
        assert (layout.start, layout.vlr) == (start, bytes(vlr))
        assert [b for _, b in layout.table] == [b for _, b in table]
        assert sum(c for c, _ in layout.table) == N
        with_extra = bool(layout.selection & lazrs.SELECTIVE_DECOMPRESS_ALL_EXTRA_BYTES)
        assert with_extra == (extra is not None)


def test_files_the_child_cannot_lay_out_are_value_errors(laz: Path, tmp_path: Path) -> None:
    from treeloc.io._laz_child import read_layout

    las = tmp_path / "points.las"
    write_points(las, np.zeros((10, 3)), np.arange(10.0))
    cut = tmp_path / "cut.laz"
    cut.write_bytes(laz.read_bytes()[: laz.stat().st_size // 2])
    short = tmp_path / "short.laz"
    short.write_bytes(b"LASF")
    for path in (las, cut, short):
        with pytest.raises(ValueError):
            read_layout(path)


def test_a_prelaunched_child_is_adopted_and_gives_laspys_records(laz: Path) -> None:
    from treeloc.io import _laz_child

    with _laz_child.prelaunched(laz), _laz_child.prelaunched(laz):  # one child
        assert len(_laz_child._PRELAUNCHED) == 1
        launched = next(iter(_laz_child._PRELAUNCHED.values()))
        decoder = LazDecoder.start(laz)
        assert decoder is not None and decoder._child is launched
        assert not _laz_child._PRELAUNCHED  # taken
    got = [r.array.copy() for r in decoder]  # the decoder's now: the block's end left it
    want = _laspy_chunks(laz, _laz_child.CHUNK_POINTS)
    assert [len(g) for g in got] == [len(w) for w in want]
    for g, w in zip(got, want, strict=True):
        for name in ("X", "Y", "Z", "gps_time"):
            assert np.array_equal(g[name], w[name])


def test_the_child_decodes_with_one_thread(laz: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """lazrs's pool in the child has DECODE_THREADS (1) threads: the parent's cores map passes."""
    from treeloc.io import _laz_child

    envs = []
    real = subprocess.Popen

    def popen(*args, **kwargs):  # type: ignore[no-untyped-def]
        envs.append(kwargs.get("env"))
        return real(*args, **kwargs)

    monkeypatch.setattr(_laz_child.subprocess, "Popen", popen)
    monkeypatch.setenv("RAYON_NUM_THREADS", "7")  # the parent's own setting is not the child's
    launch = _laz_child.Launch(laz, 1000)
    try:
        assert launch.layout()[0] > 0  # the child runs, with that environment
    finally:
        launch.close()
    assert _laz_child.DECODE_THREADS == 1
    assert envs[0]["RAYON_NUM_THREADS"] == "1" and envs[0]["PATH"] == os.environ["PATH"]


def test_a_prelaunched_child_not_adopted_is_stopped(laz: Path, tmp_path: Path) -> None:
    from treeloc.io import _laz_child

    folder = tmp_path / "s"
    folder.mkdir()
    (folder / "points.laz").write_bytes(laz.read_bytes())
    with _laz_child.prelaunched(folder):
        (launched,) = _laz_child._PRELAUNCHED.values()
        other = LazDecoder.start(folder / "points.laz", 2_000)  # other chunks: its own child
        assert other is not None and other._child is not launched
        other.close()
    assert launched.child.poll() is not None and not _laz_child._PRELAUNCHED
    las = tmp_path / "points.las"
    write_points(las, np.zeros((10, 3)), np.arange(10.0))
    for survey in (las, tmp_path, tmp_path / "missing.laz"):  # nothing to start
        with _laz_child.prelaunched(survey):
            assert not _laz_child._PRELAUNCHED


def test_treeloc_map_decodes_with_the_child_it_started_first(
    orchard: dict[str, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """`treeloc map` starts decoding a survey's points.laz before it imports the pipeline, and
    its reader adopts that child."""
    from treeloc.cli import main
    from treeloc.io import _laz_child

    adopted = []
    real = _laz_child.adopt

    def adopt(path: Path, chunk_points: int) -> _laz_child.Launch | None:
        adopted.append(real(path, chunk_points))
        return adopted[-1]

    monkeypatch.setattr(_laz_child, "adopt", adopt)
    assert main(["map", str(orchard["map"]), "-o", str(tmp_path / "m.gpkg"), "-q"]) == 0
    assert len(adopted) == 1 and adopted[0] is not None
    assert adopted[0].path == str((orchard["map"] / "points.laz").resolve())
    assert not _laz_child._PRELAUNCHED
    # a command that fails before it reads the survey leaves no child decoding
    assert main(["map", str(orchard["map"]), "-o", str(tmp_path / "m.gpkg"), "-q"]) == 2
    assert len(adopted) == 1 and not _laz_child._PRELAUNCHED


def test_a_child_that_cannot_start_leaves_the_decoding_to_a_thread(
    laz: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A child that dies before it says anything (here: no Python to run it) is no error: a
    thread decodes (``auto``); asked for a process, it is one (``process``)."""
    monkeypatch.setattr(sys, "executable", "/bin/false")
    decoder = LazDecoder.start(laz, 49_999)
    assert decoder is not None and decoder.backend == "thread"
    got = [r.array.copy() for r in decoder]
    want = _laspy_chunks(laz, 49_999)
    assert all(np.array_equal(g["X"], w["X"]) for g, w in zip(got, want, strict=True))
    with laspy.open(laz) as reader:
        header = reader.header
    with pytest.raises((EOFError, BrokenPipeError)):  # gone before or after it got its job
        LazDecoder(laz, header, 49_999, "process")


def test_chunk_arrays_are_one_fresh_block_or_ordinary_memory(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from treeloc.io import las

    for populated in (True, False):
        if not populated:  # no anonymous mmap: the same arrays in ordinary memory

            def no_mmap(*args: object, **kwargs: object) -> None:
                raise OSError("no mmap here")

            monkeypatch.setattr(las.mmap, "mmap", no_mmap)
        xyz, t = las.chunk_arrays(1000)
        assert xyz.shape == (1000, 3) and t.shape == (1000,)
        assert xyz.dtype == t.dtype == np.float64 and xyz.flags.writeable and t.flags.writeable
        assert xyz.flags.c_contiguous
        xyz[:] = 1.0
        t[:] = 2.0  # no overlap: writing one leaves the other
        assert np.all(xyz == 1.0) and np.all(t == 2.0)
        empty_xyz, empty_t = las.chunk_arrays(0)
        assert empty_xyz.shape == (0, 3) and empty_t.shape == (0,)


def test_a_small_files_ring_slots_hold_its_points_not_a_full_chunk(laz: Path) -> None:
    from treeloc.io._laz_child import CHUNK_POINTS, read_layout

    layout = read_layout(laz)
    largest = max(c for c, _ in layout.table)
    assert CHUNK_POINTS > N  # the file is smaller than one chunk
    assert layout.slot_bytes(CHUNK_POINTS) == (N + largest) * layout.item
    assert layout.slot_bytes(10_000) == (10_000 + largest) * layout.item
