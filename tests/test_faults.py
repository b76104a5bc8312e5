"""SIGKILL at named moments: the previous output stays byte-identical (or absent), the new one
is whole, and the next run removes whatever temporary file the killed one left.

Most kills happen in a forked child running ``treeloc.cli.main`` (cheap: it inherits this
process's imports); two use the real ``treeloc`` process, one killed from outside at a moment
it does not choose. Kill points: ``TREELOC_KILL_AT=NAME[:N]`` (see :mod:`treeloc.io.atomic`).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from treeloc.io.atomic import OLD_MARKER, PART_MARKER
from treeloc.io.mapfile import read_map

Forked = Callable[..., int]
KILLED = -signal.SIGKILL


def digest(path: Path) -> dict[str, str]:
    """SHA-256 of a file, or of every file under a folder (by relative path)."""
    if path.is_file():
        return {"": hashlib.sha256(path.read_bytes()).hexdigest()}
    return {
        str(p.relative_to(path)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(path.rglob("*"))
        if p.is_file()
    }


def leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if PART_MARKER in p.name or OLD_MARKER in p.name)


# ------------------------------------------------------------------ treeloc map


@pytest.mark.parametrize("point", ["after_temp_write"])
def test_map_killed_before_the_rename_keeps_the_previous_map(
    point: str, orchard: dict[str, Path], tmp_path: Path, forked: Forked
) -> None:
    target = tmp_path / "map.gpkg"
    shutil.copyfile(orchard["gpkg"], target)
    before = digest(target)
    argv = ["map", str(orchard["reverse"]), "-o", str(target), "--overwrite", "-q"]
    assert forked(argv, kill_at=point) == KILLED
    assert digest(target) == before
    assert leftovers(tmp_path), "the kill should have left a temporary map behind"
    assert forked(argv) == 0
    assert leftovers(tmp_path) == []  # the next run removed the dead run's temporary files
    assert digest(target) != before and read_map(target).n_trees > 0


def test_map_killed_after_the_rename_leaves_the_whole_new_map(
    orchard: dict[str, Path], tmp_path: Path, forked: Forked
) -> None:
    target = tmp_path / "map.gpkg"
    shutil.copyfile(orchard["gpkg"], target)
    before = digest(target)
    argv = ["map", str(orchard["reverse"]), "-o", str(target), "--overwrite", "-q"]
    assert forked(argv, kill_at="after_rename") == KILLED
    assert digest(target) != before
    assert read_map(target).n_trees == len(read_map(target).trees) > 0  # whole and readable


def test_first_map_killed_leaves_no_map_and_the_rerun_works(
    orchard: dict[str, Path], tmp_path: Path, forked: Forked
) -> None:
    target = tmp_path / "map.gpkg"
    argv = ["map", str(orchard["reverse"]), "-o", str(target), "-q"]
    assert forked(argv, kill_at="after_temp_write") == KILLED
    assert not target.exists()
    assert forked(argv) == 0  # no --overwrite needed: nothing was left under the name
    assert read_map(target).n_trees > 0 and leftovers(tmp_path) == []


def test_real_treeloc_map_sigkilled(
    orchard: dict[str, Path], tmp_path: Path, forked: Forked
) -> None:
    """The installed command itself, in a fresh interpreter, killed while its map is half done."""
    target = tmp_path / "map.gpkg"
    target.write_bytes(b"the previous map")
    env = {**os.environ, "TREELOC_KILL_AT": "after_temp_write"}
    cmd = [
        sys.executable,
        "-m",
        "treeloc",
        "map",
        str(orchard["reverse"]),
        "-o",
        str(target),
        "--overwrite",
        "-q",
    ]
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert res.returncode == KILLED, res.stderr
    assert target.read_bytes() == b"the previous map"
    assert leftovers(tmp_path)
    assert forked(cmd[3:]) == 0
    assert leftovers(tmp_path) == [] and read_map(target).n_trees > 0


# ------------------------------------------------------------------ treeloc calibrate (in place)


@pytest.mark.parametrize("point", ["after_temp_write", "before_rename"])
def test_calibrate_killed_keeps_the_map(
    point: str, orchard: dict[str, Path], tmp_path: Path, forked: Forked
) -> None:
    target = tmp_path / "map.gpkg"
    shutil.copyfile(orchard["gpkg"], target)
    before = digest(target)
    argv = ["calibrate", str(target), str(orchard["repeat"]), "-q"]
    assert forked(argv, kill_at=point) == KILLED
    assert digest(target) == before
    assert leftovers(tmp_path)
    if point == "before_rename":
        return  # one clean rerun is enough to show the clean-up
    assert forked(argv) == 0
    assert leftovers(tmp_path) == []
    assert read_map(target).provenance["likelihood_source"].startswith("self-calibrated")


# ------------------------------------------------------------------ treeloc simulate (a folder)


SIM = ["--small", "--scenario", "reverse", "--rate-hz", "2", "-q"]


def _meta_seed(folder: Path) -> int:
    return int(json.loads((folder / "truth" / "meta.json").read_text())["seed"])


@pytest.fixture()
def previous_survey(tmp_path: Path, forked: Forked) -> Path:
    out = tmp_path / "survey"
    assert forked(["simulate", str(out), "--seed", "1", *SIM]) == 0
    (out / "notes.txt").write_text("the user's own file")  # kept by --overwrite
    return out


@pytest.mark.parametrize(
    "point",
    ["simulate_after_points", "dir_before_swap"],
)
def test_simulate_killed_before_the_swap_keeps_the_previous_survey(
    point: str, previous_survey: Path, forked: Forked
) -> None:
    out = previous_survey
    before = digest(out)
    argv = ["simulate", str(out), "--seed", "2", "--overwrite", *SIM]
    assert forked(argv, kill_at=point) == KILLED
    assert digest(out) == before
    assert leftovers(out.parent), "the kill should have left a half-built folder behind"
    assert forked(argv) == 0
    assert leftovers(out.parent) == []
    assert _meta_seed(out) == 2 and (out / "notes.txt").read_text() == "the user's own file"


def test_simulate_killed_after_the_swap_has_the_whole_new_survey(
    previous_survey: Path, forked: Forked
) -> None:
    out = previous_survey
    argv = ["simulate", str(out), "--seed", "2", "--overwrite", *SIM]
    assert forked(argv, kill_at="dir_after_swap") == KILLED
    assert _meta_seed(out) == 2 and (out / "points.laz").is_file()
    assert (out / "notes.txt").read_text() == "the user's own file"
    assert forked(argv) == 0 and leftovers(out.parent) == []


def test_simulate_killed_between_fallback_renames_restores_the_old_survey(
    previous_survey: Path, forked: Forked
) -> None:
    """Without an atomic exchange (not Linux), the old folder is moved aside first."""
    out = previous_survey
    before = digest(out)
    argv = ["simulate", str(out), "--seed", "2", *SIM]
    assert forked([*argv, "--overwrite"], kill_at="dir_between_renames", no_exchange=True) == KILLED
    assert not out.exists()  # the moment between the two renames
    # the next run puts the old survey back first, so without --overwrite it is refused
    assert forked(argv) == 2
    assert digest(out) == before and leftovers(out.parent) == []


def test_first_simulate_killed_leaves_no_folder_and_the_rerun_works(
    tmp_path: Path, forked: Forked
) -> None:
    out = tmp_path / "survey"
    argv = ["simulate", str(out), *SIM]
    assert forked(argv, kill_at="simulate_after_points") == KILLED
    assert not out.exists()
    assert forked(argv) == 0  # no "already exists", no "no points"
    assert leftovers(tmp_path) == [] and (out / "truth" / "meta.json").is_file()


def test_real_treeloc_simulate_killed_from_outside(tmp_path: Path, forked: Forked) -> None:
    """SIGKILL sent by someone else, as soon as the half-built folder appears."""
    out = tmp_path / "survey"
    cmd = [sys.executable, "-m", "treeloc", "simulate", str(out), *SIM]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 300
        while not leftovers(tmp_path) and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.005)
        proc.send_signal(signal.SIGKILL)
    finally:
        code = proc.wait()
    if code == KILLED:
        assert not out.exists() or (out / "truth" / "meta.json").is_file()
    assert forked(cmd[3:]) in (0, 2)  # 2: the killed run had already finished
    assert leftovers(tmp_path) == [] and (out / "truth" / "meta.json").is_file()


# ------------------------------------------------------------------ several outputs


def test_kill_between_renames_leaves_each_output_whole(tmp_path: Path) -> None:
    """All or none holds for failures and Ctrl-C; a SIGKILL between two renames (microseconds)
    can leave the first output new and the second old, but never half of either."""
    a, b = tmp_path / "a.csv", tmp_path / "b.csv"
    a.write_text("old a")
    b.write_text("old b")
    code = (
        "from treeloc.io.atomic import write_all; "
        f"write_all([({str(a)!r}, 'new a'), ({str(b)!r}, 'new b')], overwrite=True)"
    )
    env = {**os.environ, "TREELOC_KILL_AT": "between_renames"}
    res = subprocess.run([sys.executable, "-c", code], env=env, timeout=120)
    assert res.returncode == KILLED
    assert (a.read_text(), b.read_text()) == ("new a", "old b")
    env["TREELOC_KILL_AT"] = "before_rename"
    a.write_text("old a")
    assert subprocess.run([sys.executable, "-c", code], env=env, timeout=120).returncode == KILLED
    assert (a.read_text(), b.read_text()) == ("old a", "old b")
    assert subprocess.run([sys.executable, "-c", code], timeout=120).returncode == 0
    assert (a.read_text(), b.read_text()) == ("new a", "new b") and leftovers(tmp_path) == []


def test_kill_point_counts_passes(tmp_path: Path) -> None:
    code = (
        "from treeloc.io.atomic import kill_point\n"
        "for i in range(5):\n"
        "    print(i, flush=True)\n"
        "    kill_point('here')\n"
    )
    env = {**os.environ, "TREELOC_KILL_AT": "elsewhere,here:3"}
    res = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60
    )
    assert res.returncode == KILLED and res.stdout.split() == ["0", "1", "2"]
