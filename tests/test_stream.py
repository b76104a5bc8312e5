"""Streaming map (issue 13.2): a survey read in chunks maps to the same trees as in memory, each
row pass is processed once its points are read, and bad input fails the same way."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path

import laspy
import numpy as np
import pytest
from typer.testing import CliRunner

import treeloc.io.bag as bag
import treeloc.pipeline as pipeline
from treeloc.cli import app
from treeloc.errors import InputError
from treeloc.io.las import LasChunks, read_points, write_points
from treeloc.io.stream import BagStream, FileStream, open_stream
from treeloc.io.survey import SurveySource, load_survey
from treeloc.pipeline import ArrayStream, SurveyTrees, map_survey, map_survey_stream
from treeloc.simulate import Scenario, simulate, write_survey
from treeloc.survey import Survey
from treeloc.treemap import TREE_COLUMNS

SEED = 20261213


def assert_same_map(a: SurveyTrees, b: SurveyTrees) -> None:
    """Same trees (every column, bit for bit, and signatures) and same passes."""
    assert len(a.trees) > 20
    for c in TREE_COLUMNS:
        np.testing.assert_array_equal(getattr(a.trees, c), getattr(b.trees, c), err_msg=c)
    for sig in ("height_signature", "volume_signature"):
        sa, sb = getattr(a.trees, sig), getattr(b.trees, sig)
        np.testing.assert_array_equal(sa.values, sb.values)
        np.testing.assert_array_equal(sa.offsets, sb.offsets)
    assert [p.row.row_id for p in a.passes] == [p.row.row_id for p in b.passes]
    for pa, pb in zip(a.passes, b.passes, strict=True):
        assert pa.line_offset_m == pb.line_offset_m
        np.testing.assert_array_equal(pa.features.height, pb.features.height)
        np.testing.assert_array_equal(pa.segmentation.states, pb.segmentation.states)
    np.testing.assert_array_equal(a.survey.origin, b.survey.origin)
    assert a.survey.sensor_side == b.survey.sensor_side
    assert a.n_points == b.n_points


@pytest.fixture(scope="module")
def sim():  # type: ignore[no-untyped-def]
    return simulate(Scenario.STOPREVERSE, orchard_seed=3, seed=0, small=True, rate_hz=10.0)


@pytest.fixture(scope="module")
def laz(sim, tmp_path_factory: pytest.TempPathFactory) -> Path:  # type: ignore[no-untyped-def]
    return write_survey(tmp_path_factory.mktemp("stream") / "laz", sim)


@pytest.fixture(scope="module")
def in_memory(laz: Path) -> SurveyTrees:
    return map_survey(load_survey(laz))


@pytest.mark.parametrize("chunk_points", [7919, 1 << 21])
def test_laz_stream_maps_the_same_trees(
    laz: Path, in_memory: SurveyTrees, chunk_points: int
) -> None:
    stream = open_stream(laz, chunk_points=chunk_points)
    assert isinstance(stream, FileStream) and stream.n_chunks == -(
        -in_memory.n_points // chunk_points
    )
    got = map_survey_stream(stream)
    assert_same_map(in_memory, got)
    assert len(got.survey) == 0 and all(p.point_index.size == 0 for p in got.passes)


@pytest.mark.parametrize("kind", ["rosbag1", "rosbag2"])
def test_bag_stream_maps_the_same_trees(
    sim, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, kind: str
) -> None:  # type: ignore[no-untyped-def]
    path = write_survey(tmp_path / "bag", sim, format=kind)
    want = map_survey(load_survey(path))
    monkeypatch.setattr(bag, "CHUNK_RETURNS", 4096)  # many chunks: passes end mid-stream
    stream = open_stream(SurveySource(path))
    assert isinstance(stream, BagStream) and stream.sensor_side is None  # the mounting decides
    assert_same_map(want, map_survey_stream(stream))
    assert stream.sensor_side == 1 and stream.report.n_points == want.n_points


def test_iter_bag_yields_what_read_bag_reads(
    sim, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:  # type: ignore[no-untyped-def]
    path = write_survey(tmp_path / "bag", sim, format="rosbag2")
    whole = bag.read_bag(path)
    monkeypatch.setattr(bag, "CHUNK_RETURNS", 5000)
    items = list(bag.iter_bag(path))
    start, chunks = items[0], items[1:]
    assert isinstance(start, bag.BagStart) and len(chunks) > 10
    np.testing.assert_array_equal(start.trajectory.xyz, whole.trajectory.xyz)
    np.testing.assert_array_equal(start.origin, whole.origin)
    np.testing.assert_array_equal(np.concatenate([c.time for c in chunks]), whole.time)
    np.testing.assert_array_equal(np.concatenate([c.xyz for c in chunks]), whole.xyz)
    assert {c.sensor_side for c in chunks} == {whole.sensor_side}  # LaserScan: the first scan


@dataclass
class Recording:
    """A stream that records how many points it has handed on, and when passes are processed."""

    inner: ArrayStream
    side_after: int = 0  # sensor_side stays None until this many chunks were read
    decoding_cores: int = 0
    read: int = 0
    chunks_read: int = 0
    done: threading.Event = field(default_factory=threading.Event)  # the last chunk was read

    trajectory = property(lambda self: self.inner.trajectory)
    origin = property(lambda self: self.inner.origin)
    sources = property(lambda self: self.inner.sources)
    n_chunks = property(lambda self: self.inner.n_chunks)

    @property
    def sensor_side(self) -> int | None:
        return self.inner.sensor_side if self.chunks_read >= self.side_after else None

    def chunks(self) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        self.read = self.chunks_read = 0
        for xyz, t in self.inner.chunks():
            self.read += len(t)
            self.chunks_read += 1
            yield xyz, t
        self.chunks_read = 10**9
        self.done.set()


def _record_processing(monkeypatch: pytest.MonkeyPatch, stream: Recording) -> list[tuple[int, int]]:
    """(row_id, points read when it was handed on to be mapped) of every processed pass, in
    the order the passes were mapped (by threads: sort by the second item for the order
    handed on)."""
    seen: list[tuple[int, int]] = []
    real = pipeline._map_pass

    def spy(parts, row, points, side, cfg, n_read):  # type: ignore[no-untyped-def]
        assert points is stream and n_read <= stream.read
        seen.append((row.row_id, n_read))
        return real(parts, row, points, side, cfg, n_read)

    monkeypatch.setattr(pipeline, "_map_pass", spy)
    return seen


def test_a_pass_is_processed_once_a_chunk_reaches_past_its_end(
    sim, monkeypatch: pytest.MonkeyPatch
) -> None:  # type: ignore[no-untyped-def]
    s: Survey = sim.survey
    chunk = 5000
    want = map_survey(s)
    stream = Recording(ArrayStream(s, chunk))
    seen = _record_processing(monkeypatch, stream)
    got = map_survey_stream(stream)
    assert_same_map(want, got)
    rows = {p.row.row_id: p.row for p in got.passes}
    assert len(seen) == len(rows) >= 3
    seen.sort(key=lambda r: (r[1], r[0]))  # the order handed on
    for row_id, read in seen[:-1]:
        end = rows[row_id].t_end
        first_late = int(np.searchsorted(s.gps_time, end + pipeline.PASS_LATE_S, side="right"))
        # read up to the chunk holding the first point PASS_LATE_S after its end, no further
        assert read <= (first_late // chunk + 1) * chunk, (row_id, read, first_late)
    assert seen[0][1] < len(s) // 2  # the first pass is long done before the survey is read


@pytest.mark.parametrize(("decoding_cores", "n_cores", "peak"), [(0, 2, 2), (1, 2, 1), (1, 3, 2)])
def test_the_reading_keeps_its_cores_until_its_last_chunk(
    sim, monkeypatch: pytest.MonkeyPatch, decoding_cores: int, n_cores: int, peak: int
) -> None:  # type: ignore[no-untyped-def]
    """With two pass threads on two cores and a reading that keeps a core busy (a LAZ decoder),
    one pass at a time is mapped until the last chunk is read, then two; without, two from the
    start (and on a third core too)."""
    s: Survey = sim.survey
    monkeypatch.setattr(pipeline, "PASS_THREADS", 2)
    monkeypatch.setattr(pipeline, "CORES", n_cores)
    monkeypatch.setattr(pipeline, "PASSES_IN_HAND", 1000)  # the reading never waits
    stream = Recording(ArrayStream(s, 5000), decoding_cores=decoding_cores)
    lock, side_by_side = threading.Lock(), threading.Event()
    active, peak_while_reading = [0], [0]
    real = pipeline._map_pass

    def spy(*args):  # type: ignore[no-untyped-def]
        with lock:
            active[0] += 1
            if not stream.done.is_set():
                peak_while_reading[0] = max(peak_while_reading[0], active[0])
            if active[0] >= 2:
                side_by_side.set()
        # hold the core until a second pass is mapped alongside, or the reading is done
        while not (side_by_side.is_set() or stream.done.is_set()):
            side_by_side.wait(0.01)
        try:
            return real(*args)
        finally:
            with lock:
                active[0] -= 1

    monkeypatch.setattr(pipeline, "_map_pass", spy)
    assert_same_map(map_survey(s), map_survey_stream(stream))
    assert peak_while_reading[0] == peak
    assert side_by_side.is_set()  # two at a time, at the latest once the reading was done


def test_passes_wait_for_the_sensor_side(sim, monkeypatch: pytest.MonkeyPatch) -> None:  # type: ignore[no-untyped-def]
    s: Survey = replace(sim.survey, sensor_side=1)
    want = map_survey(s)
    stream = Recording(ArrayStream(s, 5000), side_after=40)
    seen = _record_processing(monkeypatch, stream)
    assert_same_map(want, map_survey_stream(stream))
    assert len(seen) == len(want.passes) and min(read for _, read in seen) >= 40 * 5000


def test_points_out_of_time_order_map_the_same(sim, monkeypatch: pytest.MonkeyPatch) -> None:  # type: ignore[no-untyped-def]
    s: Survey = sim.survey
    rng = np.random.default_rng(SEED)
    print("seed", SEED)
    # Blocks of points swapped across pass ends: points arrive for passes already complete.
    blocks = np.array_split(np.arange(len(s)), 40)
    order = np.concatenate([blocks[i] for i in rng.permutation(len(blocks))])
    shuffled = replace(s, xyz=s.xyz[order], gps_time=s.gps_time[order])
    calls = []
    real = pipeline._stream_passes

    def spy(*args, **kwargs):  # type: ignore[no-untyped-def]
        calls.append(kwargs["in_order"])
        return real(*args, **kwargs)

    monkeypatch.setattr(pipeline, "_stream_passes", spy)
    assert_same_map(map_survey(s), map_survey_stream(ArrayStream(shuffled, 5000)))
    assert calls == [True, False]  # a late point was seen: read again, keeping every pass
    # Disorder within passes only (no late point) is sorted without a second reading.
    calls.clear()
    local = np.concatenate(
        [b[rng.permutation(b.size)] for b in np.array_split(np.arange(len(s)), 400)]
    )
    jittered = replace(s, xyz=s.xyz[local], gps_time=s.gps_time[local])
    assert_same_map(map_survey(s), map_survey_stream(ArrayStream(jittered, 1 << 22)))
    assert calls == [True]


def test_a_survey_without_passes(sim) -> None:  # type: ignore[no-untyped-def]
    s: Survey = sim.survey
    still = replace(s.trajectory, xyz=np.zeros_like(s.trajectory.xyz))  # never moves
    s = replace(s, trajectory=still)
    a, b = map_survey(s), map_survey_stream(ArrayStream(s, 10000))
    assert len(a.trees) == len(b.trees) == 0 and a.passes == b.passes == []
    assert b.n_points == len(s)


def test_las_chunks_equal_read_points(tmp_path: Path) -> None:
    rng = np.random.default_rng(SEED + 1)
    n = 10007
    xyz = rng.uniform(-300, 300, (n, 3)).round(3)
    t = np.sort(rng.uniform(1e5, 2e5, n))
    origin = np.array([612345.4, 6123456.7, 12.0])
    for fmt, name in ((6, "a.laz"), (1, "b.las"), (3, "c.laz")):
        extra = {"intensity_x": rng.uniform(0, 1, n).astype(np.float32)}
        write_points(tmp_path / name, xyz, t, origin, extra=extra, point_format=fmt)
        want_xyz, want_t, _ = read_points(tmp_path / name, origin)
        chunks = LasChunks(tmp_path / name, origin, chunk_points=1000)
        parts = list(chunks)
        assert len(parts) == len(chunks) == 11 and len(parts[-1][1]) == 7
        np.testing.assert_array_equal(np.concatenate([p[0] for p in parts]), want_xyz)
        np.testing.assert_array_equal(np.concatenate([p[1] for p in parts]), want_t)
        assert list(chunks)[3][1][0] == want_t[3000]  # iterates again from the start


def test_las_chunks_read_a_time_extra_dimension(tmp_path: Path) -> None:
    header = laspy.LasHeader(point_format=0, version="1.2")
    header.add_extra_dim(laspy.ExtraBytesParams(name="time", type=np.float64))
    las = laspy.LasData(header)
    las.x, las.y, las.z = np.arange(5.0), np.zeros(5), np.ones(5)
    las["time"] = np.arange(5.0) + 10
    las.write(tmp_path / "p.las")
    parts = list(LasChunks(tmp_path / "p.las", np.zeros(3), chunk_points=2))
    np.testing.assert_array_equal(np.concatenate([p[1] for p in parts]), np.arange(5.0) + 10)
    np.testing.assert_array_equal(np.concatenate([p[0] for p in parts])[:, 0], np.arange(5.0))


def _bad_laz(folder: Path, what: str) -> Path:
    bad = folder / "points.laz"
    if what == "outside":  # the last chunk's last point lies after the trajectory
        xyz, t, origin = read_points(bad)
        t[-1] += 1000.0
        write_points(bad, xyz, t, origin)
    elif what == "far":  # the last point lies 5 km off the route (a header or frame error)
        xyz, t, origin = read_points(bad)
        xyz[-1, 0] += 5000.0
        write_points(bad, xyz, t, origin)
    elif what == "nan_time":
        xyz, t, origin = read_points(bad)
        t[-1] = np.nan
        write_points(bad, xyz, t, origin)
    elif what == "not_las":
        bad.write_bytes(b"this is not a point cloud")
    elif what == "truncated":
        data = bad.read_bytes()
        bad.write_bytes(data[: len(data) // 2])
    elif what == "no_points":
        write_points(bad, np.zeros((0, 3)), np.zeros(0))
    return bad


@pytest.mark.parametrize(
    ("what", "needle"),
    [
        ("outside", "outside the trajectory's span"),
        ("far", "from the trajectory in trajectory.csv"),
        ("nan_time", "GPS time holds NaN or inf"),
        ("not_las", "not a LAS/LAZ file"),
        ("truncated", "truncated or incomplete file"),
        ("no_points", "holds no points"),
    ],
)
def test_cli_map_bad_points_is_one_line_and_writes_nothing(
    laz: Path, tmp_path: Path, what: str, needle: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    import shutil

    from treeloc.io import las

    monkeypatch.setattr(las, "CHUNK_POINTS", 5000)  # many chunks: the problem is in the last
    folder = tmp_path / "s"
    shutil.copytree(laz, folder)
    bad = _bad_laz(folder, what)
    with pytest.raises(InputError) as info:  # the in-memory reader says the same
        load_survey(folder)
    in_memory_message = str(info.value)
    out = tmp_path / "m.gpkg"
    res = CliRunner().invoke(app, ["map", str(folder), "-o", str(out), "--quiet"])
    assert res.exit_code == 2, res.output
    line = res.output.strip()
    assert line.startswith("treeloc: error:") and needle in line and str(bad) in line
    assert "\n" not in line and not out.exists() and list(tmp_path.glob("m.gpkg*")) == []
    assert line == f"treeloc: error: {in_memory_message}"


def test_cli_map_is_the_streamed_map(laz: Path, in_memory: SurveyTrees, tmp_path: Path) -> None:
    from treeloc.io.mapfile import read_map

    res = CliRunner().invoke(app, ["map", str(laz), "-o", str(tmp_path / "m.gpkg")])
    assert res.exit_code == 0, res.output
    assert f"from {in_memory.n_points:,} points" in res.output
    m = read_map(tmp_path / "m.gpkg")
    np.testing.assert_array_equal(m.trees.tree_id, in_memory.trees.tree_id)
    np.testing.assert_array_equal(m.trees.x, in_memory.trees.x + in_memory.survey.origin[0])
    np.testing.assert_array_equal(m.trees.y, in_memory.trees.y + in_memory.survey.origin[1])
