"""The one atomic writer: links written through, devices never replaced, stdout for CSVs,
stale temporary files of dead runs removed (and only those), folders swapped whole."""

from __future__ import annotations

import os
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from treeloc.cli import main
from treeloc.errors import InputError, OutputExistsError
from treeloc.io import atomic
from treeloc.io.atomic import (
    KILL_ENV,
    atomic_dir,
    atomic_path,
    check_output,
    open_output,
    remove_stale_parts,
    with_run_json,
    write_all,
    write_bytes,
)


def dead_pid() -> int:
    """The pid of a process that has exited (and been reaped)."""
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_writing_through_a_symlink_replaces_the_file_not_the_link(tmp_path: Path) -> None:
    real = tmp_path / "data" / "trees.csv"
    real.parent.mkdir()
    real.write_text("old")
    link = tmp_path / "trees.csv"
    link.symlink_to(Path("data") / "trees.csv")  # relative, as users make them
    with pytest.raises(OutputExistsError):
        write_bytes(link, b"new", overwrite=False)
    write_bytes(link, b"new", overwrite=True)
    assert link.is_symlink() and os.readlink(link) == str(Path("data") / "trees.csv")
    assert real.read_text() == "new"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data", "trees.csv"]


def test_a_symlinked_folder_is_written_through(tmp_path: Path) -> None:
    (tmp_path / "real").mkdir()
    (tmp_path / "alias").symlink_to(tmp_path / "real")
    write_bytes(tmp_path / "alias" / "x.csv", b"1")
    assert (tmp_path / "real" / "x.csv").read_bytes() == b"1"


def test_devices_are_never_replaced_but_csv_streams_through() -> None:
    with (
        pytest.raises(InputError, match="character device"),
        atomic_path("/dev/null", overwrite=True),
    ):
        pass
    with open_output("/dev/null", overwrite=False) as fh:  # no --overwrite: nothing is replaced
        fh.write("discarded\n")
    assert stat.S_ISCHR(os.stat("/dev/null").st_mode)
    assert with_run_json("/dev/null") == [Path("/dev/null")]  # no /dev/null.run.json


def test_stdout_for_csv_only(capsys: pytest.CaptureFixture[str]) -> None:
    with open_output("-") as fh:
        fh.write("a,b\n1,2\n")
    assert capsys.readouterr().out == "a,b\n1,2\n"
    with pytest.raises(InputError, match="cannot be written to stdout"):
        check_output("-", overwrite=True)
    assert with_run_json("-") == [Path("-")]


def test_stdout_gets_nothing_when_the_output_fails(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(RuntimeError), open_output("-") as fh:
        fh.write("half a table")
        raise RuntimeError("failed mid-way")
    assert capsys.readouterr().out == ""


def test_replacing_keeps_the_mode_and_new_files_follow_the_umask(tmp_path: Path) -> None:
    old = tmp_path / "old.csv"
    old.write_text("x")
    old.chmod(0o640)
    write_bytes(old, b"y")
    assert stat.S_IMODE(old.stat().st_mode) == 0o640
    umask = os.umask(0o027)
    try:
        write_bytes(tmp_path / "new.csv", b"z")
    finally:
        os.umask(umask)
    assert stat.S_IMODE((tmp_path / "new.csv").stat().st_mode) == 0o640


def test_stale_parts_of_dead_runs_are_removed_and_only_those(tmp_path: Path) -> None:
    dead, alive = dead_pid(), os.getppid()
    stale = [
        f".map.part-{dead}-abc123.gpkg",
        f".map.part-{dead}-abc123.gpkg-journal",
        f".map.part-{dead}-x_9.gpkg-wal",
    ]
    kept = [
        f".map.part-{alive}-def456.gpkg",  # another run, still going
        f".map.part-{dead}-abc123.csv",  # another target (map.csv)
        f".mapx.part-{dead}-abc123.gpkg",  # another target (mapx.gpkg)
        "map.gpkg.bak",
        ".map.gpkg",
    ]
    for name in stale + kept:
        (tmp_path / name).write_text("x")
    removed = remove_stale_parts(tmp_path / "map.gpkg")
    assert sorted(p.name for p in removed) == sorted(stale)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(kept)
    write_bytes(tmp_path / "map.csv", b"1")  # writing map.csv clears its own leftovers
    assert not (tmp_path / f".map.part-{dead}-abc123.csv").exists()


def test_several_outputs_all_or_none(tmp_path: Path) -> None:
    a, b = tmp_path / "a.csv", tmp_path / "b.csv"
    with pytest.raises(InputError, match="output folder does not exist"):
        write_all([(a, "1"), (tmp_path / "no" / "b.csv", "2")])
    assert list(tmp_path.iterdir()) == []
    b.write_text("mine")
    with pytest.raises(OutputExistsError):
        write_all([(a, "1"), (b, "2")])
    assert list(tmp_path.iterdir()) == [b] and b.read_text() == "mine"
    with pytest.raises(InputError, match="same file"):
        write_all([(a, "1"), (tmp_path / "." / "a.csv", "2")])
    with pytest.raises(RuntimeError), atomic.atomic_paths([a, tmp_path / "c.csv"]) as (ta, tc):
        ta.write_text("1")
        tc.write_text("2")
        raise RuntimeError("fails before the renames")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["b.csv"]
    write_all([(a, "1"), (b, "2")], overwrite=True)
    assert (a.read_text(), b.read_text()) == ("1", "2")


def test_atomic_dir_swaps_whole_and_keeps_foreign_files(tmp_path: Path) -> None:
    out = tmp_path / "survey"
    with atomic_dir(out) as tmp:
        (tmp / "points.laz").write_text("v1")
        (tmp / "truth").mkdir()
        (tmp / "truth" / "meta.json").write_text("v1")
    (out / "notes.txt").write_text("mine")
    (out / "truth" / "mine.txt").write_text("mine too")
    inode = (out / "notes.txt").stat().st_ino
    with pytest.raises(OutputExistsError), atomic_dir(out):
        pass
    with pytest.raises(RuntimeError), atomic_dir(out, overwrite=True) as tmp:
        (tmp / "points.laz").write_text("half")
        raise RuntimeError("failed while building")
    assert (out / "points.laz").read_text() == "v1" and [p.name for p in tmp_path.iterdir()] == [
        "survey"
    ]
    with atomic_dir(out, overwrite=True) as tmp:
        (tmp / "points.laz").write_text("v2")
        (tmp / "truth").mkdir()
        (tmp / "truth" / "meta.json").write_text("v2")
    assert (out / "points.laz").read_text() == "v2" and (
        out / "truth" / "meta.json"
    ).read_text() == "v2"
    assert (out / "notes.txt").read_text() == "mine" and (out / "notes.txt").stat().st_ino == inode
    assert (out / "truth" / "mine.txt").read_text() == "mine too"
    assert [p.name for p in tmp_path.iterdir()] == ["survey"]


def test_atomic_dir_without_exchange_and_the_restore_of_a_moved_folder(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(atomic, "_rename_exchange", lambda a, b: False)
    out = tmp_path / "survey"
    out.mkdir()
    (out / "a").write_text("old")
    with atomic_dir(out, overwrite=True) as tmp:
        (tmp / "a").write_text("new")
    assert (out / "a").read_text() == "new" and [p.name for p in tmp_path.iterdir()] == ["survey"]
    # a run killed between its two renames: the old folder aside, nothing under the name
    aside = tmp_path / f".survey.old-{dead_pid()}-k1"
    out.rename(aside)
    with pytest.raises(OutputExistsError):  # put back first, so it is not silently replaced
        atomic.check_output_dir(out)
    assert (out / "a").read_text() == "new" and not aside.exists()


def test_folder_mode_follows_the_umask(tmp_path: Path) -> None:
    umask = os.umask(0o022)
    try:
        with atomic_dir(tmp_path / "s") as tmp:
            (tmp / "f").write_text("x")
    finally:
        os.umask(umask)
    assert stat.S_IMODE((tmp_path / "s").stat().st_mode) == 0o755


# ------------------------------------------------------------------ through the command line


def test_export_overwrite_symlinks_and_stdout(
    orchard: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    gpkg = str(orchard["gpkg"])
    real = tmp_path / "real.csv"
    real.write_text("previous")
    link = tmp_path / "trees.csv"
    link.symlink_to(real)
    assert main(["export", gpkg, "--trees", str(link)]) == 2
    assert real.read_text() == "previous"
    assert (
        main(
            [
                "export",
                gpkg,
                "--trees",
                str(link),
                "--rows",
                str(tmp_path / "rows.csv"),
                "--overwrite",
            ]
        )
        == 0
    )
    assert link.is_symlink() and real.read_text().startswith("tree_id,row_id,index,x,y")
    capsys.readouterr()
    assert main(["export", gpkg, "--rows", "-"]) == 0
    out, err = capsys.readouterr()
    assert out == (tmp_path / "rows.csv").read_bytes().decode() and err == ""


def test_localise_to_stdout_has_no_run_json_and_summary_on_stderr(
    orchard: dict[str, Path], tmp_path: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    cwd = os.getcwd()
    os.chdir(tmp_path)
    try:
        code = main(["localise", str(orchard["repeat"]), "-m", str(orchard["gpkg"]), "-o", "-"])
    finally:
        os.chdir(cwd)
    out, err = capfd.readouterr()
    assert code == 0, err
    assert out.startswith("obs_id,pass_id,time,x,y,width,tree_id,probability")
    assert "matched to" in err and "matched to" not in out
    assert list(tmp_path.iterdir()) == []  # no file named '-', no '-.run.json'


def test_debug_shows_the_traceback(
    monkeypatch: pytest.MonkeyPatch, orchard: dict[str, Path], tmp_path: Path
) -> None:
    import treeloc.io.mapfile

    def boom(_p: object, **_k: object) -> None:
        raise RuntimeError("boom")

    monkeypatch.setattr(treeloc.io.mapfile, "read_map", boom)
    argv = ["export", str(orchard["gpkg"]), "--trees", str(tmp_path / "t.csv")]
    assert main(argv) == 1
    with pytest.raises(RuntimeError, match="boom"):
        main(["--debug", *argv])
    monkeypatch.setenv("TREELOC_DEBUG", "1")
    with pytest.raises(RuntimeError, match="boom"):
        main(argv)


def test_ctrl_c_in_the_real_command(tmp_path: Path) -> None:
    """SIGINT to a running ``treeloc simulate`` (in a fresh interpreter), sent by the process
    itself once its survey folder is complete beside the target (the named point
    ``dir_before_swap``): 130, one line, and no temporary folder left (the clean-up runs as
    the interrupt unwinds)."""
    out = tmp_path / "survey"
    cmd = [sys.executable, "-m", "treeloc", "simulate", str(out), "--small", "--rate-hz", "2"]
    env = {**os.environ, KILL_ENV: "dir_before_swap=INT"}
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert proc.returncode == 130, proc.stderr
    assert proc.stderr.strip() == "treeloc: interrupted, nothing written"
    assert list(tmp_path.iterdir()) == []


def test_export_history_and_report_write_their_run_json(
    orchard: dict[str, Path], tmp_path: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    """Contract: the provenance of an output FILE goes to FILE.run.json, written with FILE (all
    or none), none for stdout. Before, only localise and update wrote one."""
    import json

    gpkg = str(orchard["gpkg"])
    outs = {n: tmp_path / n for n in ("t.csv", "r.csv", "p.csv", "h.csv", "page.html")}
    export = ["export", gpkg, "--trees", str(outs["t.csv"]), "--rows", str(outs["r.csv"])]
    assert main([*export, "--plants", str(outs["p.csv"]), "-q"]) == 0
    assert main(["history", gpkg, "-o", str(outs["h.csv"]), "-q"]) == 0
    assert main(["report", gpkg, "-o", str(outs["page.html"]), "-q"]) == 0
    for name, path in outs.items():
        record = json.loads(path.with_name(name + ".run.json").read_text())
        assert record["output"] == str(path) and record["inputs"][0]["path"] == gpkg
        assert record["command"] in ("export", "history", "report")
    # a stale run.json is an existing output: nothing is written, the CSV included
    outs["t.csv"].unlink()
    assert main(export[:4]) == 2
    assert not outs["t.csv"].exists()
    # stdout gets none
    cwd = os.getcwd()
    os.chdir(tmp_path / "..")
    try:
        assert main(["history", gpkg, "-o", "-", "-q"]) == 0
    finally:
        os.chdir(cwd)
    assert not list(tmp_path.parent.glob("-*"))
    capfd.readouterr()


def test_an_output_that_is_an_input_is_refused_even_with_overwrite(
    orchard: dict[str, Path], tmp_path: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    """`--overwrite` replaces outputs, never the survey or the map the command reads."""
    import hashlib
    import shutil

    survey = tmp_path / "day"
    shutil.copytree(orchard["repeat"], survey)
    gpkg = tmp_path / "m.gpkg"
    shutil.copy(orchard["gpkg"], gpkg)
    files = [survey / "points.laz", survey / "trajectory.csv", gpkg]
    before = [hashlib.sha256(p.read_bytes()).hexdigest() for p in files]
    loc = ["localise", str(survey), "-m", str(gpkg), "--overwrite", "-q"]
    for argv in (
        ["map", str(survey), "-o", str(files[1]), "--overwrite", "-q"],
        [*loc, "-o", str(files[0])],
        [*loc, "-o", str(gpkg)],
        [*loc, "-o", str(tmp_path / "m.csv"), "--poses", str(files[1])],
        ["update", str(gpkg), str(survey), "--changes", str(files[0]), "--overwrite", "-q"],
    ):
        assert main(argv) == 2, argv
        err = capfd.readouterr().err
        assert err.count("\n") == 1 and "is an input of this command" in err
    assert [hashlib.sha256(p.read_bytes()).hexdigest() for p in files] == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["day", "m.gpkg"]
