"""The console command's first module: a `treeloc map` survey guessed before the CLI loads."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from treeloc._entry import MAP_VALUE_OPTIONS, ROOT_FLAGS, map_survey


@pytest.mark.parametrize(
    ("args", "want"),
    [
        (["map", "day1", "-o", "m.gpkg"], ("day1", None)),
        (["-q", "map", "-o", "m.gpkg", "day1", "--overwrite"], ("day1", None)),
        (["-vv", "--debug", "map", "day1", "-o", "m.gpkg"], ("day1", None)),
        (["map", "pts.laz", "-t", "traj.csv", "-o", "m.gpkg"], ("pts.laz", "traj.csv")),
        (["map", "pts.laz", "--trajectory=traj.csv", "--output=m.gpkg"], ("pts.laz", "traj.csv")),
        (["map", "-ttraj.csv", "-om.gpkg", "pts.laz"], ("pts.laz", "traj.csv")),
        (["map", "--set", "rows.band_near_m=0.5", "--crs", "EPSG:32754", "day1"], ("day1", None)),
        (["map", "-o", "m.gpkg", "--", "-odd-name"], ("-odd-name", None)),
        (["map", "day1", "day2", "-o", "m.gpkg"], None),  # not a valid command: no guess
        (["map", "-o"], None),
        (["map", "day1", "--help"], None),
        (["localise", "day2", "-m", "map.gpkg"], None),
        (["--version"], None),
        ([], None),
    ],
)
def test_the_survey_of_a_map_command_line_is_guessed(args: list[str], want: object) -> None:
    assert map_survey(args) == want


def test_the_guess_knows_every_option_of_the_map_command() -> None:
    """The options that take a value, and the root's flags, as the CLI defines them: an option
    added to `treeloc map` and not here would make its value be taken for the survey."""
    import typer.main

    from treeloc.cli import app

    root = typer.main.get_command(app)
    command = root.commands["map"]  # type: ignore[attr-defined]
    takes_value = {
        o
        for p in command.params
        if p.opts[0].startswith("-") and not (p.is_flag or p.count)
        for o in p.opts
    }
    assert takes_value == MAP_VALUE_OPTIONS
    root_flags = {o for p in root.params if p.opts != ["--version"] for o in p.opts}
    assert root_flags == ROOT_FLAGS


def test_the_console_command_starts_the_decoding_before_the_cli_loads(tmp_path: Path) -> None:
    """`python -m treeloc map` (the console script's entry) has a child decoding the survey's
    points.laz when typer is imported, and the reader adopts it: one child in all."""
    import numpy as np

    from treeloc.io.las import write_points

    survey, output = tmp_path / "s", tmp_path / "m.gpkg"
    survey.mkdir()
    write_points(survey / "points.laz", np.zeros((10, 3)), np.arange(10.0))
    probe = (
        "import sys, runpy\n"
        "from treeloc.io import _laz_child\n"
        "real = _laz_child.Launch\n"
        "def launch(*a, **k):\n"
        "    print('launch typer=%d' % ('typer' in sys.modules), flush=True)\n"
        "    return real(*a, **k)\n"
        "_laz_child.Launch = launch\n"
        "import treeloc._entry as e\n"
        f"sys.argv = ['treeloc', '-q', 'map', {str(survey)!r}, '-o', {str(output)!r}]\n"
        "try:\n"
        "    e.main()\n"
        "except BaseException as exc:\n"
        "    print('ended', type(exc).__name__)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", probe], capture_output=True, text=True, timeout=120
    ).stdout
    assert out.splitlines()[0] == "launch typer=0"
    assert out.count("launch") == 1


def _python(code: str) -> subprocess.CompletedProcess[str]:
    """``code`` run by a fresh interpreter (its exit code and output)."""
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)


def test_a_finished_command_ends_at_once_with_its_handlers_run_and_its_output_flushed() -> None:
    probe = (
        "import atexit, sys, tempfile, threading\n"
        "from pathlib import Path\n"
        "from treeloc._entry import exit_at_once\n"
        "atexit.register(lambda: print('handler ran'))\n"
        "keep = tempfile.TemporaryDirectory()\n"
        "print(keep.name)\n"
        "sys.stdout.write('unflushed')\n"
        "sys.stderr.write('to stderr')\n"
        "exit_at_once(3)\n"
        "print('never')\n"
    )
    res = _python(probe)
    assert res.returncode == 3
    lines = res.stdout.splitlines()
    assert lines[1:] == ["unflushedhandler ran"] and "never" not in res.stdout
    assert res.stderr == "to stderr"
    assert not Path(lines[0]).exists()  # the temporary folder's finalizer ran


def test_a_command_with_a_thread_still_running_ends_as_ever() -> None:
    probe = (
        "import threading, time\n"
        "from treeloc._entry import exit_at_once\n"
        "t = threading.Thread(target=time.sleep, args=(0.5,))\n"
        "t.start()\n"
        "print('returned', exit_at_once(4))\n"
        "t.join()\n"
        "print('joined')\n"
    )
    res = _python(probe)
    assert res.returncode == 0
    assert res.stdout.splitlines() == ["returned 4", "joined"]


@pytest.mark.parametrize(("command", "collecting"), [("map", False), ("config", True)])
def test_a_map_from_the_console_runs_without_automatic_collections(
    tmp_path: Path, command: str, collecting: bool
) -> None:
    """`treeloc map` makes little cyclic garbage and its collections only re-traverse what
    its imports made: off for the command; other commands collect as ever."""
    args = (
        ["map", str(tmp_path), "-o", str(tmp_path / "m.gpkg")]
        if command == "map"
        else ["config", "show"]
    )
    probe = (
        "import gc, sys\n"
        "import treeloc.cli\n"
        "treeloc.cli.main = lambda: print('collecting', gc.isenabled()) or 0\n"
        "import treeloc._entry as e\n"
        f"sys.argv = ['treeloc', *{args!r}]\n"
        "e.main()\n"
    )
    res = _python(probe)
    assert res.returncode == 0, res.stderr
    assert res.stdout.split() == ["collecting", str(collecting)]
