"""treeloc batch on a real Dask cluster: local worker processes, and a scheduler + worker
started as separate processes on localhost."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from treeloc.batch import output_names

TREELOC = [sys.executable, "-m", "treeloc"]


def _summary(path: Path) -> list[dict[str, str]]:
    with path.open() as fh:
        return list(csv.DictReader(fh))


def test_output_names_are_unique(tmp_path: Path) -> None:
    (tmp_path / "a").mkdir()
    names = output_names([tmp_path / "a", tmp_path / "a", tmp_path / "x.laz", tmp_path / "a"])
    assert names == ["a", "a-2", "x", "a-3"]


def test_batch_localise_on_a_local_cluster_one_bad_survey_fails_alone(
    orchard: dict[str, Path], tmp_path: Path
) -> None:
    bad = tmp_path / "bad"
    bad.mkdir()
    out = tmp_path / "out"
    res = subprocess.run(
        [
            *TREELOC,
            "batch",
            "localise",
            str(orchard["repeat"]),
            str(bad),
            str(orchard["reverse"]),
            "-m",
            str(orchard["gpkg"]),
            "-o",
            str(out),
            "--workers",
            "2",
            "-q",
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert res.returncode == 1, res.stderr
    rows = _summary(out / "summary.csv")
    assert [r["status"] for r in rows] == ["ok", "error", "ok"]
    assert "no points.laz" in rows[1]["error"] and "\n" not in rows[1]["error"]
    assert int(rows[0]["trees"]) > 10
    for name in ("repeat", "reverse"):
        with (out / f"{name}.csv").open() as fh:
            matches = list(csv.DictReader(fh))
        assert len(matches) >= 5 and "tree_id" in matches[0]
    assert not (out / "bad.csv").exists()
    # existing outputs are never replaced without --overwrite, and nothing runs
    again = subprocess.run(
        [
            *TREELOC,
            "batch",
            "localise",
            str(orchard["repeat"]),
            "-m",
            str(orchard["gpkg"]),
            "-o",
            str(out),
        ],
        capture_output=True,
        text=True,
    )
    assert again.returncode == 2 and "already exists" in again.stderr


def test_batch_map_through_an_external_scheduler(orchard: dict[str, Path], tmp_path: Path) -> None:
    sched_file = tmp_path / "scheduler.json"
    env = {**os.environ, "DASK_DISTRIBUTED__WORKER__DAEMON": "False"}
    dask = [sys.executable, "-m", "distributed.cli"]
    sched = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "distributed.cli.dask_scheduler",
            "--host",
            "127.0.0.1",
            "--port",
            "0",
            "--no-dashboard",
            "--scheduler-file",
            str(sched_file),
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env=env,
    )
    worker = None
    try:
        for _ in range(300):
            if sched_file.exists() and sched_file.stat().st_size > 0:
                break
            time.sleep(0.1)
        address = json.loads(sched_file.read_text())["address"]
        assert address.startswith("tcp://127.0.0.1:")
        worker = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "distributed.cli.dask_worker",
                "--scheduler-file",
                str(sched_file),
                "--nworkers",
                "1",
                "--nthreads",
                "1",
                "--host",
                "127.0.0.1",
                "--no-dashboard",
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            env=env,
        )
        out = tmp_path / "maps"
        res = subprocess.run(
            [
                *TREELOC,
                "batch",
                "map",
                str(orchard["map"]),
                "-o",
                str(out),
                "--scheduler",
                address,
                "-q",
            ],
            capture_output=True,
            text=True,
            timeout=600,
        )
        assert res.returncode == 0, res.stderr
        assert [r["status"] for r in _summary(out / "summary.csv")] == ["ok"]
        assert (out / "map.gpkg").stat().st_size > 0
        del dask
    finally:
        for p in (worker, sched):
            if p is not None:
                p.terminate()
                try:
                    p.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    p.kill()


@pytest.mark.parametrize(
    "args, message",
    [
        (["batch", "localise", "x", "-o", "o"], "needs -m"),
        (["batch", "map", "-o", "o"], "missing argument SURVEYS"),
    ],
)
def test_batch_usage_errors(tmp_path: Path, args: list[str], message: str) -> None:
    res = subprocess.run([*TREELOC, *args], capture_output=True, text=True, cwd=tmp_path)
    assert res.returncode == 2 and message in res.stderr


def test_batch_takes_the_survey_options_of_one_survey(tmp_path: Path) -> None:
    """--sensor-side (and the bag options) reach every survey of a batch, as for `treeloc map`:
    a left-looking survey maps only with it (before: batch had no survey options at all)."""
    from treeloc.simulate import Scenario, simulate, write_survey

    left = write_survey(
        tmp_path / "left",
        simulate(Scenario.REPEAT, orchard_seed=3, seed=1, small=True, rate_hz=6.0, sensor_side=-1),
    )
    out = tmp_path / "out"
    cmd = [*TREELOC, "batch", "map", str(left), "--workers", "1", "-q"]
    res = subprocess.run(
        [*cmd, "-o", str(out), "--sensor-side", "left"], capture_output=True, text=True, timeout=600
    )
    assert res.returncode == 0, res.stderr
    assert int(_summary(out / "summary.csv")[0]["trees"]) > 10
    assert (out / "left.gpkg").is_file() and (out / "summary.csv.run.json").is_file()
    right = subprocess.run([*cmd, "-o", str(tmp_path / "r")], capture_output=True, text=True)
    assert right.returncode == 1
    assert "--sensor-side left" in _summary(tmp_path / "r" / "summary.csv")[0]["error"]
    bad = subprocess.run(
        [*cmd, "-o", str(tmp_path / "x"), "--extrinsic", "1,2"], text=True, capture_output=True
    )
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "--extrinsic" in bad.stderr
    assert not (tmp_path / "x").exists()
