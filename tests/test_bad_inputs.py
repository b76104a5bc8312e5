"""A corpus of bad inputs and faults, tried as a new user would, through ``treeloc.cli.main``.

Each case builds its own bad input and runs one command. Every case must end with the stated
exit status (2 unless said), exactly one stderr line that names the file (or option) and the
problem, no traceback, and no file created, changed or removed anywhere in the case's folder or
in the shared example orchard. Output-path cases also prove the check comes before any work:
reading the survey is made to fail the test.
"""

from __future__ import annotations

import errno
import hashlib
import os
import re
import signal
import struct
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from treeloc.cli import main
from treeloc.io.las import write_points
from treeloc.io.trajectory import COLUMNS

ORIGIN = np.array([612345.0, 6123456.0, 80.0])
ROOT = os.geteuid() == 0 if hasattr(os, "geteuid") else False


# ------------------------------------------------------------------ inputs


def write_traj(path: Path, rows: np.ndarray, header: str = ",".join(COLUMNS)) -> Path:
    np.savetxt(path, rows, delimiter=",", header=header, comments="", fmt="%.17g")
    return path


def straight_traj(n: int = 101, t0: float = 100.0, speed: float = 1.0) -> np.ndarray:
    """(n, 7) poses driving east at ``speed`` m/s for (n - 1) / 10 s, yaw 0."""
    t = t0 + np.arange(n) / 10.0
    x = ORIGIN[0] + speed * (t - t0)
    z = np.zeros(n)
    return np.column_stack([t, x, ORIGIN[1] + z, ORIGIN[2] + z, z, z, z])


def good_survey(folder: Path, n_points: int = 300, ext: str = "laz") -> Path:
    """A survey that loads (10 m straight east, points beside the path, on its clock)."""
    folder.mkdir(parents=True, exist_ok=True)
    write_traj(folder / "trajectory.csv", straight_traj())
    rng = np.random.default_rng(0)
    xyz = rng.uniform(0, 10, size=(n_points, 3))
    write_points(folder / f"points.{ext}", xyz, np.linspace(100.5, 109.5, n_points), origin=ORIGIN)
    return folder


def patch_bytes(path: Path, offset: int, fmt: str, value: float | int) -> Path:
    b = bytearray(path.read_bytes())
    struct.pack_into(fmt, b, offset, value)
    path.write_bytes(bytes(b))
    return path


# LAS public header offsets (identical in 1.2 and 1.4)
SCALE_X, SCALE_Y, SCALE_Z, OFFSET_X, OFFSET_Y = 131, 139, 147, 155, 163


# ------------------------------------------------------------------ cases


@dataclass
class Env:
    """What a case builds with: its own folder, a loadable survey in it, the shared orchard."""

    tmp: Path
    orchard: dict[str, Path]
    monkeypatch: pytest.MonkeyPatch

    @property
    def survey(self) -> Path:
        s = self.tmp / "s"
        return s if s.is_dir() else good_survey(s)

    @property
    def gpkg(self) -> str:
        return str(self.orchard["gpkg"])


@dataclass
class Expect:
    argv: list[str]
    names: str  # must appear in the error line (the file, folder or option)
    says: str  # regex the error line must match (the problem)
    code: int = 2
    before_work: bool = False  # the failure must come before the survey is read
    prefix: str = "treeloc: error: "
    extra_check: Callable[[], None] | None = field(default=None)


CASES: dict[str, Callable[[Env], Expect]] = {}


def case(fn: Callable[[Env], Expect]) -> Callable[[Env], Expect]:
    return register(fn.__name__, fn)


def register(name: str, fn: Callable[[Env], Expect]) -> Callable[[Env], Expect]:
    assert name not in CASES, name
    CASES[name] = fn
    return fn


def _map(e: Env, *extra: str, survey: Path | None = None) -> list[str]:
    return ["map", str(survey or e.survey), "-o", str(e.tmp / "m.gpkg"), *extra]


# ---- usage errors: one line, exit 2, no box


@case
def usage_unknown_command(e: Env) -> Expect:
    return Expect(["mpa", "x"], "mpa", r"no such command.*did you mean map")


@case
def usage_unknown_command_plain(e: Env) -> Expect:
    return Expect(["frobnicate"], "frobnicate", r"no such command")


@case
def usage_unknown_option(e: Env) -> Expect:
    return Expect(_map(e, "--bogus"), "--bogus", r"no such option")


@case
def usage_unknown_root_option(e: Env) -> Expect:
    return Expect(["--bogus", "map"], "--bogus", r"no such option")


@case
def usage_bad_mode(e: Env) -> Expect:
    argv = ["localise", str(e.survey), "-m", e.gpkg, "-o", str(e.tmp / "o.csv"), "--mode", "bogus"]
    return Expect(
        argv, "--mode", r"^treeloc: error: --mode: 'bogus' is not one of online, offline$"
    )


@case
def usage_bad_direction(e: Env) -> Expect:
    argv = [
        "localise",
        str(e.survey),
        "-m",
        e.gpkg,
        "-o",
        str(e.tmp / "o.csv"),
        "--direction",
        "up",
    ]
    return Expect(argv, "--direction", r"'up' is not one of known, unknown")


@case
def usage_bad_model(e: Env) -> Expect:
    argv = ["localise", str(e.survey), "-m", e.gpkg, "-o", str(e.tmp / "o.csv"), "--model", "hmm"]
    return Expect(argv, "--model", r"'hmm' is not one of mirrored, paper")


@case
def usage_bad_sensor_side_map(e: Env) -> Expect:
    return Expect(
        _map(e, "--sensor-side", "up"), "--sensor-side", r"'up' is not one of right, left"
    )


@case
def usage_bad_sensor_side_localise(e: Env) -> Expect:
    argv = [
        "localise",
        str(e.survey),
        "-m",
        e.gpkg,
        "-o",
        str(e.tmp / "o.csv"),
        "--sensor-side",
        "top",
    ]
    return Expect(argv, "--sensor-side", r"'top' is not one of right, left")


@case
def usage_start_row_not_integer(e: Env) -> Expect:
    argv = ["localise", str(e.survey), "-m", e.gpkg, "-o", str(e.tmp / "o.csv"), "--start-row", "x"]
    return Expect(argv, "--start-row", r"'x' is not an integer")


@case
def usage_start_row_float(e: Env) -> Expect:
    argv = ["localise", str(e.survey), "-m", e.gpkg, "-o", str(e.tmp / "o.csv"), "--start-row=1.5"]
    return Expect(argv, "--start-row", r"'1.5' is not an integer")


@case
def usage_start_row_not_in_map(e: Env) -> Expect:
    argv = [
        "localise",
        str(e.survey),
        "-m",
        e.gpkg,
        "-o",
        str(e.tmp / "o.csv"),
        "--start-row",
        "999",
    ]
    return Expect(argv, "--start-row", r"map has no row 999", before_work=True)


@case
def usage_missing_survey(e: Env) -> Expect:
    return Expect(["map"], "SURVEY", r"missing argument")


@case
def usage_missing_output(e: Env) -> Expect:
    return Expect(["map", str(e.survey)], "--output", r"missing option")


@case
def usage_option_without_value(e: Env) -> Expect:
    return Expect(["map", str(e.survey), "-o"], "-o", r"requires an argument")


@case
def usage_localise_missing_map(e: Env) -> Expect:
    return Expect(
        ["localise", str(e.survey), "-o", str(e.tmp / "o.csv")], "--map", r"missing option"
    )


@case
def usage_seeds_zero(e: Env) -> Expect:
    return Expect(
        ["experiment", "table1", "--seeds", "0", "-o", str(e.tmp / "x")],
        "--seeds",
        r"must be >= 1, not 0",
    )


@case
def usage_seeds_not_integer(e: Env) -> Expect:
    return Expect(
        ["experiment", "table1", "--seeds", "many"], "--seeds", r"'many' is not an integer"
    )


@case
def usage_experiment_trees_not_taken(e: Env) -> Expect:
    return Expect(
        ["experiment", "table1", "--trees", "individual", "-o", str(e.tmp / "x")],
        "--trees",
        r"only table2, .* take --trees individual",
    )


@case
def usage_experiment_trees_unknown(e: Env) -> Expect:
    return Expect(
        ["experiment", "table2", "--trees", "oak", "-o", str(e.tmp / "x")],
        "--trees",
        r"must be simple or individual",
    )


@case
def usage_config_format(e: Env) -> Expect:
    return Expect(
        ["config", "show", "--format", "xml"], "--format", r"'xml' is not one of yaml, json"
    )


@case
def usage_export_nothing(e: Env) -> Expect:
    return Expect(["export", e.gpkg], "nothing to export", r"--trees")


@case
def usage_calibrate_no_surveys(e: Env) -> Expect:
    return Expect(["calibrate", e.gpkg], "SURVEYS", r"missing argument")


@case
def usage_simulate_seed_word(e: Env) -> Expect:
    return Expect(["simulate", str(e.tmp / "o"), "--seed", "x"], "--seed", r"'x' is not an integer")


@case
def usage_simulate_rate_word(e: Env) -> Expect:
    return Expect(
        ["simulate", str(e.tmp / "o"), "--rate-hz", "fast"], "--rate-hz", r"'fast' is not a number"
    )


@case
def usage_unknown_experiment(e: Env) -> Expect:
    return Expect(
        ["experiment", "table9", "-o", str(e.tmp / "x")],
        "table9",
        r"unknown|no such|not one of|choose",
    )


# ---- simulate options: nan, inf, huge, negative; output folder


def _sim(e: Env, *extra: str, out: Path | None = None) -> list[str]:
    return ["simulate", str(out or e.tmp / "o"), "--small", *extra]


for _opt, _val, _says in (
    ("--range-noise-m", "nan", r"must be from 0 to 1 m, not nan"),
    ("--range-noise-m", "inf", r"not inf"),
    ("--range-noise-m", "1e6", r"not 1e\+06"),
    ("--range-noise-m", "-0.1", r"not -0.1"),
    ("--seed", "-1", r"from 0 to 2\^64 - 1, not -1"),
    ("--orchard-seed", "-5", r"not -5"),
    ("--seed", str(2**70), r"not 1180591620717411303424"),
    ("--rate-hz", "nan", r"not nan"),
    ("--rate-hz", "inf", r"not inf"),
    ("--rate-hz", "0", r"not 0"),
    ("--rate-hz", "-3", r"not -3"),
    ("--rate-hz", "80", r"not 80"),
    ("--angular-resolution-deg", "nan", r"not nan"),
    ("--angular-resolution-deg", "0.25", r"0.5 or 1, not 0.25"),
    ("--scenario", "nope", r"unknown scenario 'nope'"),
):

    def _make(e: Env, opt: str = _opt, val: str = _val, says: str = _says) -> Expect:
        return Expect(_sim(e, f"{opt}={val}"), opt, says, before_work=True)

    register(
        f"simulate_{_opt.strip('-').replace('-', '_')}_"
        f"{_val.replace('-', 'neg').replace('.', 'p')}",
        _make,
    )


@case
def simulate_outdir_is_a_file(e: Env) -> Expect:
    f = e.tmp / "o"
    f.write_text("mine")
    return Expect(_sim(e), str(f), r"exists and is not a folder", before_work=True)


@case
def simulate_outdir_not_empty(e: Env) -> Expect:
    d = e.tmp / "o"
    d.mkdir()
    (d / "keep.txt").write_text("mine")
    return Expect(_sim(e), str(d), r"already exists.*--overwrite", before_work=True)


@case
def simulate_outdir_parent_missing(e: Env) -> Expect:
    out = e.tmp / "no" / "such" / "o"
    return Expect(
        _sim(e, out=out), str(out.parent), r"output folder does not exist", before_work=True
    )


@case
def simulate_outdir_parent_is_file(e: Env) -> Expect:
    (e.tmp / "f").write_text("x")
    out = e.tmp / "f" / "o"
    return Expect(_sim(e, out=out), str(e.tmp / "f"), r"is a file, not a folder", before_work=True)


@case
def simulate_outdir_stdout(e: Env) -> Expect:
    return Expect(
        ["simulate", "-", "--small"], "-", r"cannot be written to stdout", before_work=True
    )


@case
def simulate_outdir_dangling_link(e: Env) -> Expect:
    link = e.tmp / "o"
    link.symlink_to(e.tmp / "gone")
    return Expect(
        _sim(e, out=link),
        str(link),
        r"symbolic link to .*gone, which does not exist",
        before_work=True,
    )


@case
def simulate_outdir_unwritable(e: Env) -> Expect:
    out = Path("/proc/treeloc-survey")
    return Expect(
        _sim(e, out=out), "/proc", r"cannot create files in this folder", before_work=True
    )


# ---- output paths of `map`: checked before any work, nothing replaced that should not be


@case
def out_is_a_folder(e: Env) -> Expect:
    (e.tmp / "d").mkdir()
    return Expect(
        ["map", str(e.survey), "-o", str(e.tmp / "d")],
        str(e.tmp / "d"),
        r"is a folder, not a file",
        before_work=True,
    )


@case
def out_is_a_folder_overwrite(e: Env) -> Expect:
    (e.tmp / "d").mkdir()
    argv = ["map", str(e.survey), "-o", str(e.tmp / "d"), "--overwrite"]
    return Expect(argv, str(e.tmp / "d"), r"is a folder, not a file", before_work=True)


@case
def out_parent_is_a_file(e: Env) -> Expect:
    (e.tmp / "f").write_text("x")
    out = e.tmp / "f" / "m.gpkg"
    return Expect(
        ["map", str(e.survey), "-o", str(out)],
        str(e.tmp / "f"),
        r"is a file, not a folder",
        before_work=True,
    )


@case
def out_parent_missing(e: Env) -> Expect:
    out = e.tmp / "nowhere" / "m.gpkg"
    return Expect(
        ["map", str(e.survey), "-o", str(out)],
        str(out.parent),
        r"output folder does not exist",
        before_work=True,
    )


@case
def out_folder_unwritable(e: Env) -> Expect:
    return Expect(
        ["map", str(e.survey), "-o", "/proc/m.gpkg"],
        "/proc",
        r"cannot create files in this folder",
        before_work=True,
    )


@case
def out_folder_read_only(e: Env) -> Expect:
    if ROOT:
        pytest.skip("root can write into a read-only folder")
    d = e.tmp / "ro"
    d.mkdir()
    d.chmod(0o555)
    return Expect(
        ["map", str(e.survey), "-o", str(d / "m.gpkg")],
        str(d),
        r"cannot create files",
        before_work=True,
        extra_check=lambda: d.chmod(0o755),
    )


@case
def out_exists(e: Env) -> Expect:
    out = e.tmp / "m.gpkg"
    out.write_bytes(b"previous map")
    return Expect(
        ["map", str(e.survey), "-o", str(out)],
        str(out),
        r"already exists \(use --overwrite",
        before_work=True,
    )


@case
def out_gpkg_to_stdout(e: Env) -> Expect:
    return Expect(
        ["map", str(e.survey), "-o", "-"], "-", r"cannot be written to stdout", before_work=True
    )


@case
def out_dev_stdout(e: Env) -> Expect:
    argv = ["map", str(e.survey), "-o", "/dev/stdout", "--overwrite"]
    return Expect(argv, "/dev/stdout", r"open file descriptor", before_work=True)


def _still_char_device() -> None:
    import stat

    assert stat.S_ISCHR(os.stat("/dev/null").st_mode)


@case
def out_dev_null(e: Env) -> Expect:
    argv = ["map", str(e.survey), "-o", "/dev/null", "--overwrite"]
    return Expect(
        argv,
        "/dev/null",
        r"is a character device.*never replaces",
        before_work=True,
        extra_check=_still_char_device,
    )


@case
def out_named_pipe(e: Env) -> Expect:
    fifo = e.tmp / "pipe.gpkg"
    os.mkfifo(fifo)
    argv = ["map", str(e.survey), "-o", str(fifo), "--overwrite"]
    return Expect(argv, str(fifo), r"is a named pipe", before_work=True)


@case
def out_dangling_symlink(e: Env) -> Expect:
    link = e.tmp / "m.gpkg"
    link.symlink_to(e.tmp / "elsewhere.gpkg")
    return Expect(
        ["map", str(e.survey), "-o", str(link)],
        str(link),
        r"symbolic link to .*which does not exist",
        before_work=True,
    )


@case
def out_symlink_to_existing(e: Env) -> Expect:
    (e.tmp / "real.gpkg").write_bytes(b"previous map")
    link = e.tmp / "m.gpkg"
    link.symlink_to(e.tmp / "real.gpkg")
    return Expect(
        ["map", str(e.survey), "-o", str(link)], str(link), r"already exists", before_work=True
    )


@case
def out_symlink_to_folder(e: Env) -> Expect:
    (e.tmp / "d").mkdir()
    link = e.tmp / "m.gpkg"
    link.symlink_to(e.tmp / "d")
    return Expect(
        ["map", str(e.survey), "-o", str(link), "--overwrite"],
        str(link),
        r"is a folder",
        before_work=True,
    )


@case
def crs_unknown(e: Env) -> Expect:
    return Expect(_map(e, "--crs", "foo"), "--crs", r"'foo' is not a known CRS", before_work=True)


@case
def crs_empty(e: Env) -> Expect:
    return Expect(_map(e, "--crs", ""), "--crs", r"is not a known CRS", before_work=True)


@case
def crs_bad_code(e: Env) -> Expect:
    return Expect(
        _map(e, "--crs", "EPSG:99999999"), "--crs", r"is not a known CRS", before_work=True
    )


@case
def config_missing(e: Env) -> Expect:
    return Expect(
        _map(e, "--config", str(e.tmp / "none.yaml")),
        "none.yaml",
        r"no such config",
        before_work=True,
    )


@case
def config_not_json(e: Env) -> Expect:
    (e.tmp / "c.json").write_text("{not json")
    return Expect(_map(e, "--config", str(e.tmp / "c.json")), "c.json", r".", before_work=True)


@case
def config_unknown_setting(e: Env) -> Expect:
    return Expect(_map(e, "--set", "rows.bogus_m=1"), "bogus_m", r".", before_work=True)


@case
def config_bad_value(e: Env) -> Expect:
    return Expect(
        _map(e, "--set", "slices.slice_width_m=0"), "slice_width_m", r".", before_work=True
    )


@case
def config_set_without_equals(e: Env) -> Expect:
    return Expect(
        _map(e, "--set", "slices.slice_width_m"), "slices.slice_width_m", r".", before_work=True
    )


# ---- localise outputs and maps


def _loc(e: Env, out: str | Path, *extra: str, map_path: str | None = None) -> list[str]:
    return ["localise", str(e.survey), "-m", map_path or e.gpkg, "-o", str(out), *extra]


@case
def localise_out_is_folder(e: Env) -> Expect:
    (e.tmp / "d").mkdir()
    return Expect(_loc(e, e.tmp / "d"), str(e.tmp / "d"), r"is a folder", before_work=True)


@case
def localise_out_exists(e: Env) -> Expect:
    (e.tmp / "o.csv").write_text("previous")
    return Expect(
        _loc(e, e.tmp / "o.csv"), str(e.tmp / "o.csv"), r"already exists", before_work=True
    )


@case
def localise_run_json_exists(e: Env) -> Expect:
    (e.tmp / "o.csv.run.json").write_text("{}")
    return Expect(_loc(e, e.tmp / "o.csv"), "o.csv.run.json", r"already exists", before_work=True)


@case
def localise_out_dangling_link(e: Env) -> Expect:
    link = e.tmp / "o.csv"
    link.symlink_to(e.tmp / "gone.csv")
    return Expect(_loc(e, link), str(link), r"which does not exist", before_work=True)


@case
def localise_out_parent_missing(e: Env) -> Expect:
    out = e.tmp / "nowhere" / "o.csv"
    return Expect(_loc(e, out), str(out.parent), r"output folder does not exist", before_work=True)


@case
def localise_out_unwritable(e: Env) -> Expect:
    return Expect(_loc(e, "/proc/o.csv"), "/proc", r"cannot create files", before_work=True)


@case
def localise_map_missing(e: Env) -> Expect:
    m = e.tmp / "none.gpkg"
    return Expect(_loc(e, e.tmp / "o.csv", map_path=str(m)), str(m), r"no such", before_work=True)


@case
def localise_map_is_folder(e: Env) -> Expect:
    (e.tmp / "d.gpkg").mkdir()
    return Expect(
        _loc(e, e.tmp / "o.csv", map_path=str(e.tmp / "d.gpkg")), "d.gpkg", r".", before_work=True
    )


@case
def localise_map_is_text(e: Env) -> Expect:
    (e.tmp / "t.gpkg").write_text("not a map at all")
    return Expect(
        _loc(e, e.tmp / "o.csv", map_path=str(e.tmp / "t.gpkg")), "t.gpkg", r".", before_work=True
    )


@case
def localise_map_empty_file(e: Env) -> Expect:
    (e.tmp / "e.gpkg").write_bytes(b"")
    return Expect(
        _loc(e, e.tmp / "o.csv", map_path=str(e.tmp / "e.gpkg")), "e.gpkg", r".", before_work=True
    )


@case
def localise_map_other_sqlite(e: Env) -> Expect:
    import sqlite3

    db = e.tmp / "other.gpkg"
    with sqlite3.connect(db) as conn:
        conn.execute("CREATE TABLE t (a INTEGER)")
    conn.close()
    return Expect(_loc(e, e.tmp / "o.csv", map_path=str(db)), "other.gpkg", r".", before_work=True)


# ---- export: --overwrite, all or none, stdout


def _exp(e: Env, *extra: str) -> list[str]:
    return ["export", e.gpkg, *extra]


@case
def export_trees_exists(e: Env) -> Expect:
    (e.tmp / "t.csv").write_text("previous")
    return Expect(
        _exp(e, "--trees", str(e.tmp / "t.csv")),
        str(e.tmp / "t.csv"),
        r"already exists \(use --overwrite",
    )


@case
def export_rows_exists_trees_new(e: Env) -> Expect:
    (e.tmp / "r.csv").write_text("previous")
    argv = _exp(e, "--trees", str(e.tmp / "t.csv"), "--rows", str(e.tmp / "r.csv"))
    return Expect(argv, str(e.tmp / "r.csv"), r"already exists")


@case
def export_onto_symlink_without_overwrite(e: Env) -> Expect:
    (e.tmp / "real.csv").write_text("previous")
    (e.tmp / "t.csv").symlink_to(e.tmp / "real.csv")
    return Expect(_exp(e, "--trees", str(e.tmp / "t.csv")), str(e.tmp / "t.csv"), r"already exists")


@case
def export_rows_fail_leaves_no_trees(e: Env) -> Expect:
    argv = _exp(e, "--trees", str(e.tmp / "t.csv"), "--rows", str(e.tmp / "no" / "r.csv"))
    return Expect(argv, str(e.tmp / "no"), r"output folder does not exist")


@case
def export_both_to_stdout(e: Env) -> Expect:
    return Expect(
        _exp(e, "--trees", "-", "--rows", "-"), "-", r"only one output can be written to stdout"
    )


@case
def export_same_file_twice(e: Env) -> Expect:
    argv = _exp(e, "--trees", str(e.tmp / "x.csv"), "--rows", str(e.tmp / "x.csv"))
    return Expect(argv, "x.csv", r"same file")


@case
def export_trees_is_folder(e: Env) -> Expect:
    (e.tmp / "d").mkdir()
    return Expect(_exp(e, "--trees", str(e.tmp / "d")), str(e.tmp / "d"), r"is a folder")


@case
def export_rows_dangling_link(e: Env) -> Expect:
    (e.tmp / "r.csv").symlink_to(e.tmp / "gone.csv")
    return Expect(_exp(e, "--rows", str(e.tmp / "r.csv")), str(e.tmp / "r.csv"), r"does not exist")


@case
def export_map_missing(e: Env) -> Expect:
    m = e.tmp / "none.gpkg"
    return Expect(["export", str(m), "--trees", str(e.tmp / "t.csv")], str(m), r"no such")


@case
def export_map_not_gpkg(e: Env) -> Expect:
    (e.tmp / "bad.gpkg").write_text("not a map")
    return Expect(
        ["export", str(e.tmp / "bad.gpkg"), "--trees", str(e.tmp / "t.csv")], "bad.gpkg", r"."
    )


@case
def export_second_output_unwritable(e: Env) -> Expect:
    (e.tmp / "t.csv").write_text("previous")
    argv = _exp(e, "--trees", str(e.tmp / "t.csv"), "--rows", "/proc/r.csv", "--overwrite")
    return Expect(argv, "/proc", r"cannot create files")


# ---- calibrate (updates the map in place)


@case
def calibrate_map_missing(e: Env) -> Expect:
    m = e.tmp / "none.gpkg"
    return Expect(["calibrate", str(m), str(e.survey)], str(m), r"no such", before_work=True)


@case
def calibrate_map_is_folder(e: Env) -> Expect:
    (e.tmp / "d.gpkg").mkdir()
    return Expect(
        ["calibrate", str(e.tmp / "d.gpkg"), str(e.survey)],
        "d.gpkg",
        r"is a folder",
        before_work=True,
    )


@case
def calibrate_map_dangling_link(e: Env) -> Expect:
    link = e.tmp / "m.gpkg"
    link.symlink_to(e.tmp / "gone.gpkg")
    return Expect(
        ["calibrate", str(link), str(e.survey)], str(link), r"does not exist", before_work=True
    )


@case
def calibrate_map_is_device(e: Env) -> Expect:
    return Expect(
        ["calibrate", "/dev/null", str(e.survey)],
        "/dev/null",
        r"character device",
        before_work=True,
    )


@case
def calibrate_survey_missing(e: Env) -> Expect:
    import shutil

    shutil.copyfile(e.gpkg, e.tmp / "m.gpkg")
    return Expect(
        ["calibrate", str(e.tmp / "m.gpkg"), str(e.tmp / "none")],
        str(e.tmp / "none"),
        r"no such file or folder",
    )


@case
def calibrate_survey_truncated(e: Env) -> Expect:
    import shutil

    shutil.copyfile(e.gpkg, e.tmp / "m.gpkg")
    pts = e.survey / "points.laz"
    pts.write_bytes(pts.read_bytes()[:-40])
    return Expect(
        ["calibrate", str(e.tmp / "m.gpkg"), str(e.survey)],
        str(pts),
        r"truncated or incomplete file",
    )


# ---- survey folders and trajectories


@case
def survey_missing(e: Env) -> Expect:
    return Expect(
        _map(e, survey=e.tmp / "nothing"), str(e.tmp / "nothing"), r"no such file or folder"
    )


@case
def survey_no_points(e: Env) -> Expect:
    (e.survey / "points.laz").unlink()
    return Expect(_map(e), str(e.survey), r"survey folder has no points.laz")


@case
def survey_no_trajectory(e: Env) -> Expect:
    (e.survey / "trajectory.csv").unlink()
    return Expect(_map(e), str(e.survey), r"no trajectory.csv")


@case
def survey_folder_with_t(e: Env) -> Expect:
    argv = _map(e, "-t", str(e.survey / "trajectory.csv"))
    return Expect(argv, str(e.survey), r"drop -t")


@case
def points_without_trajectory(e: Env) -> Expect:
    good_survey(e.tmp / "p")
    (e.tmp / "p" / "trajectory.csv").unlink()
    pts = e.tmp / "p" / "points.laz"
    return Expect(["map", str(pts), "-o", str(e.tmp / "m.gpkg")], str(pts), r"-t TRAJECTORY")


@case
def trajectory_named_missing(e: Env) -> Expect:
    pts = e.survey / "points.laz"
    t = e.tmp / "none.csv"
    return Expect(
        ["map", str(pts), "-t", str(t), "-o", str(e.tmp / "m.gpkg")], str(t), r"no such file"
    )


@case
def trajectory_is_folder(e: Env) -> Expect:
    pts = e.survey / "points.laz"
    (e.tmp / "tdir").mkdir()
    return Expect(
        ["map", str(pts), "-t", str(e.tmp / "tdir"), "-o", str(e.tmp / "m.gpkg")],
        "tdir",
        r"is a folder, not a file",
    )


def _traj_case(text: str | bytes, names: str, says: str) -> Callable[[Env], Expect]:
    def make(e: Env) -> Expect:
        p = e.survey / "trajectory.csv"
        if isinstance(text, bytes):
            p.write_bytes(text)
        else:
            p.write_text(text)
        return Expect(_map(e), str(p) if names == "FILE" else names, says)

    return make


_HEADER = ",".join(COLUMNS) + "\n"
_ROW = "100.0,612345.0,6123456.0,80.0,0,0,0\n"
for _name, _text, _says in (
    ("empty", "", r"is empty"),
    ("header_only", _HEADER, r"at least two poses"),
    ("one_pose", _HEADER + _ROW, r"at least two poses"),
    ("missing_yaw", "time,x,y,z,roll,pitch\n1,2,3,4,5,6\n", r"missing column.*yaw"),
    (
        "word_in_number",
        _HEADER + _ROW + "100.1,abc,6123456.0,80.0,0,0,0\n",
        r"line 3, field 2: 'abc' is not a number",
    ),
    (
        "too_few_fields",
        _HEADER + _ROW + "100.1,612345.1,6123456.0\n",
        r"line 3 has 3 fields; the header has 7",
    ),
    (
        "too_many_fields",
        _HEADER + _ROW + "100.1,612345.1,6123456.0,80,0,0,0,9\n",
        r"line 3 has 8 fields",
    ),
    (
        "empty_field",
        _HEADER + _ROW + "100.1,,6123456.0,80.0,0,0,0\n",
        r"line 3, field 2: an empty field is not a number",
    ),
    ("nan", _HEADER + _ROW + "100.1,nan,6123456.0,80.0,0,0,0\n", r"NaN or inf"),
    ("inf", _HEADER + _ROW + "100.1,612345.1,inf,80.0,0,0,0\n", r"NaN or inf"),
    (
        "duplicated_time",
        _HEADER + "442443.494,612345.0,6123456.0,80,0,0,0\n" * 2,
        r"duplicated time 442443\.494 \(at pose 2\)$",
    ),
    (
        "time_backwards",
        _HEADER + _ROW + "99.0,612346.0,6123456.0,80.0,0,0,0\n",
        r"time is not increasing \(at pose 2\)$",
    ),
    ("semicolons_one_pose", "time;x;y;z;roll;pitch;yaw\n1;2;3;4;5;6;7\n", r"at least two poses"),
    ("binary", b"\x00\x01\x02\xff\xfe" * 50, r"not a text \(UTF-8\)"),
    (
        "not_utf8",
        (_HEADER + _ROW).encode() + b"100.1,6\xff12345.1,6123456.0,80.0,0,0,0\n",
        r"not a text \(UTF-8\)",
    ),
    ("trailing_comma", _HEADER + _ROW.replace("\n", ",\n"), r"line 2 has 8 fields"),
):
    register(f"trajectory_{_name}", _traj_case(_text, "FILE", _says))


@case
def trajectory_yaw_in_degrees(e: Env) -> Expect:
    # three rows, turning between them, yaw written in degrees
    t, x, y, yaw = [], [], [], []
    for k in range(3):
        heading = 30.0 + 180.0 * k
        s = np.arange(0, 40, 0.5)
        t.extend(100 + 80 * k + s)
        x.extend(ORIGIN[0] + 3 * k + np.cos(np.deg2rad(heading)) * s)
        y.extend(ORIGIN[1] + np.sin(np.deg2rad(heading)) * s)
        yaw.extend(np.full(s.size, heading))
    z = np.zeros(len(t))
    write_traj(e.survey / "trajectory.csv", np.column_stack([t, x, y, ORIGIN[2] + z, z, z, yaw]))
    return Expect(_map(e), "trajectory.csv", r"read as degrees: yaw must be in radians")


@case
def trajectory_never_moves(e: Env) -> Expect:
    rows = straight_traj(speed=0.0)
    write_traj(e.survey / "trajectory.csv", rows)
    return Expect(
        _map(e), "trajectory.csv", r"the vehicle did not move \(its positions span 0.00 m"
    )


@case
def localise_trajectory_in_degrees(e: Env) -> Expect:
    exp = trajectory_yaw_in_degrees(e)
    return Expect(_loc(e, e.tmp / "o.csv"), "trajectory.csv", exp.says)


@case
def localise_survey_missing(e: Env) -> Expect:
    argv = ["localise", str(e.tmp / "none"), "-m", e.gpkg, "-o", str(e.tmp / "o.csv")]
    return Expect(argv, str(e.tmp / "none"), r"no such file or folder")


# ---- LAS / LAZ files


def _las_case(
    mutate: Callable[[Path], None], says: str, ext: str = "laz"
) -> Callable[[Env], Expect]:
    def make(e: Env) -> Expect:
        folder = e.tmp / "s"
        good_survey(folder, ext=ext)
        pts = folder / f"points.{ext}"
        mutate(pts)
        return Expect(_map(e, survey=folder), str(pts), says)

    return make


def _cut(n: int | None = None, frac: float | None = None) -> Callable[[Path], None]:
    def f(p: Path) -> None:
        data = p.read_bytes()
        keep = n if n is not None else int(len(data) * (frac or 0.5))
        p.write_bytes(data[:keep])

    return f


def _damage_middle(p: Path) -> None:
    b = bytearray(p.read_bytes())
    mid = len(b) // 2
    b[mid : mid + 256] = np.random.default_rng(1).integers(0, 256, 256, dtype=np.uint8).tobytes()
    p.write_bytes(bytes(b))


def _points(xyz: np.ndarray, t: np.ndarray | None = None, fmt: int = 6) -> Callable[[Path], None]:
    def f(p: Path) -> None:
        p.unlink()
        times = np.linspace(100.5, 109.5, xyz.shape[0]) if t is None else t
        write_points(p, xyz, times, origin=ORIGIN, point_format=fmt)

    return f


def _no_gps_format(fmt: int) -> Callable[[Path], None]:
    def f(p: Path) -> None:
        import laspy

        las = laspy.LasData(laspy.LasHeader(point_format=fmt, version="1.2"))
        las.header.scales = np.array([0.001] * 3)
        las.header.offsets = ORIGIN
        las.x = ORIGIN[0] + np.arange(5.0)
        las.y = ORIGIN[1] + np.arange(5.0)
        las.z = ORIGIN[2] + np.arange(5.0)
        p.unlink()
        las.write(p)

    return f


def _set(offset: int, value: float, fmt: str = "<d") -> Callable[[Path], None]:
    def f(p: Path) -> None:
        patch_bytes(p, offset, fmt, value)

    return f


_rng = np.random.default_rng(5)
for _ext in ("laz", "las"):
    for _name, _mutate, _says in (
        ("text", lambda p: p.write_text("x,y,z\n1,2,3\n"), r"not a LAS/LAZ file"),
        ("empty", lambda p: p.write_bytes(b""), r"not a LAS/LAZ file"),
        ("truncated_half", _cut(frac=0.5), r"truncated or incomplete file"),
        ("truncated_last_bytes", _cut(n=-7), r"truncated or incomplete file"),
        ("truncated_in_vlrs", _cut(n=300), r"truncated or incomplete file"),
        ("truncated_in_header", _cut(n=100), r"truncated or incomplete file"),
        ("scale_nan", _set(SCALE_X, float("nan")), r"X scale is nan"),
        ("scale_inf", _set(SCALE_Y, float("inf")), r"Y scale is inf"),
        ("scale_zero", _set(SCALE_Z, 0.0), r"Z scale is 0\.0"),
        ("scale_negative", _set(SCALE_X, -0.001), r"X scale is -0\.001"),
        ("scale_absurd", _set(SCALE_X, 1e3), r"X scale is 1000\.0 m"),
        ("offset_nan", _set(OFFSET_X, float("nan")), r"X offset is nan"),
        ("offset_inf", _set(OFFSET_Y, float("-inf")), r"Y offset is -inf"),
        ("offset_absurd", _set(OFFSET_X, 1e300), r"X offset is 1e\+300"),
        ("one_spot", _points(np.zeros((50, 3))), r"all 50 points are at one spot"),
        ("no_points", _points(np.zeros((0, 3)), np.zeros(0)), r"holds no points"),
        ("format0_no_gps", _no_gps_format(0), r"point format 0 has no GPS time"),
        ("format2_no_gps", _no_gps_format(2), r"point format 2 has no GPS time"),
        (
            "gps_nan",
            _points(_rng.uniform(0, 9, (20, 3)), np.r_[np.linspace(101, 108, 19), np.nan]),
            r"GPS time holds NaN",
        ),
        (
            "times_outside",
            _points(_rng.uniform(0, 9, (20, 3)), np.linspace(200, 300, 20)),
            r"outside the trajectory's span",
        ),
        (
            "far_from_trajectory",
            _points(_rng.uniform(0, 9, (20, 3)) + [5000.0, 0, 0]),
            r"more than 1000.0 m from the trajectory",
        ),
    ):
        register(f"las_{_ext}_{_name}", _las_case(_mutate, _says, _ext))

register("las_laz_damaged_chunk", _las_case(_damage_middle, r"truncated or incomplete file", "laz"))
register(
    "las_las_damaged_records",
    _las_case(
        _damage_middle,
        r"from the trajectory|outside the trajectory's span|GPS time holds NaN",
        "las",
    ),
)


@case
def points_file_is_folder(e: Env) -> Expect:
    (e.tmp / "p.laz").mkdir()
    t = e.survey / "trajectory.csv"
    return Expect(
        ["map", str(e.tmp / "p.laz"), "-t", str(t), "-o", str(e.tmp / "m.gpkg")], "p.laz", r"."
    )


# ---- surveys that load but hold nothing to map: an empty map is never a success


@case
def no_row_pass_found(e: Env) -> Expect:
    # driving in a circle: never straight long enough for a row pass
    t = 100 + np.arange(0, 60, 0.1)
    a = 0.1 * (t - 100)
    z = np.zeros(t.size)
    rows = np.column_stack(
        [
            t,
            ORIGIN[0] + 10 * np.cos(a),
            ORIGIN[1] + 10 * np.sin(a),
            ORIGIN[2] + z,
            z,
            z,
            a + np.pi / 2,
        ]
    )
    write_traj(e.survey / "trajectory.csv", rows)
    return Expect(_map(e), "trajectory.csv", r"no row pass found, so no map")


@case
def row_pass_without_trees(e: Env) -> Expect:
    # a straight 30 m pass over bare, flat ground
    rows = straight_traj(n=301)
    write_traj(e.survey / "trajectory.csv", rows)
    rng = np.random.default_rng(2)
    n = 6000
    s = rng.uniform(0, 30, n)
    xyz = np.column_stack([s + 0.0, -rng.uniform(1, 6, n), rng.normal(0, 0.01, n)])
    pts = e.survey / "points.laz"
    pts.unlink()
    write_points(pts, xyz, 100 + np.sort(s), origin=ORIGIN)
    return Expect(_map(e), str(pts), r"row pass\(es\) found but no trees .*share a frame")


@case
def lidar_on_the_other_side(e: Env) -> Expect:
    # everything the LiDAR saw lies to the vehicle's left; mapped as if it looked right
    rows = straight_traj(n=301)
    write_traj(e.survey / "trajectory.csv", rows)
    rng = np.random.default_rng(3)
    n = 6000
    s = rng.uniform(0, 30, n)
    xyz = np.column_stack([s, rng.uniform(1, 6, n), rng.uniform(0, 4, n)])
    pts = e.survey / "points.laz"
    pts.unlink()
    write_points(pts, xyz, 100 + np.sort(s), origin=ORIGIN)
    return Expect(
        _map(e), str(pts), r"no points beside the vehicle on its right; .*--sensor-side left"
    )


# ---- faults: Ctrl-C, SIGTERM, internal errors, a full disk


def _signal_at(e: Env, point: str, signum: int) -> None:
    from treeloc.io import atomic

    real = atomic.kill_point

    def hit(name: str) -> None:
        real(name)
        if name == point:
            signal.raise_signal(signum)

    e.monkeypatch.setattr(atomic, "kill_point", hit)


@case
def ctrl_c_before_rename(e: Env) -> Expect:
    _signal_at(e, "before_rename", signal.SIGINT)
    argv = _exp(e, "--trees", str(e.tmp / "t.csv"), "--rows", str(e.tmp / "r.csv"))
    return Expect(
        argv,
        "interrupted",
        r"^treeloc: interrupted, nothing written$",
        code=130,
        prefix="treeloc: ",
    )


@case
def ctrl_c_during_pipeline(e: Env) -> Expect:
    import treeloc.pipeline

    # process_pass: mid-pipeline in both map_survey and map_survey_stream (treeloc map).
    e.monkeypatch.setattr(
        treeloc.pipeline, "process_pass", lambda *a, **k: signal.raise_signal(signal.SIGINT)
    )
    return Expect(
        _map(e),
        "interrupted",
        r"^treeloc: interrupted, nothing written$",
        code=130,
        prefix="treeloc: ",
    )


@case
def sigterm_before_rename(e: Env) -> Expect:
    _signal_at(e, "before_temp_write", signal.SIGTERM)
    argv = _exp(e, "--trees", str(e.tmp / "t.csv"))
    return Expect(
        argv, "terminated", r"^treeloc: terminated, nothing written$", code=143, prefix="treeloc: "
    )


@case
def internal_error_is_one_line(e: Env) -> Expect:
    import treeloc.io.export

    def boom(_m: object) -> str:
        raise RuntimeError("boom\nsecond line")

    e.monkeypatch.setattr(treeloc.io.export, "rows_csv", boom)
    argv = _exp(e, "--trees", str(e.tmp / "t.csv"), "--rows", str(e.tmp / "r.csv"))
    return Expect(
        argv,
        "RuntimeError",
        r"internal error: RuntimeError: boom second line \(rerun with --debug",
        code=1,
    )


@case
def out_of_memory_is_one_line(e: Env) -> Expect:
    import treeloc.io.mapfile

    def oom(_p: object, **_k: object) -> None:
        raise MemoryError

    e.monkeypatch.setattr(treeloc.io.mapfile, "read_map", oom)
    return Expect(_exp(e, "--trees", str(e.tmp / "t.csv")), "memory", r"out of memory", code=1)


@case
def disk_full_while_writing(e: Env) -> Expect:
    from treeloc.io import atomic

    def full(path: Path) -> None:
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))

    e.monkeypatch.setattr(atomic, "_fsync", full)
    argv = _exp(e, "--trees", str(e.tmp / "t.csv"), "--rows", str(e.tmp / "r.csv"))
    return Expect(argv, str(e.tmp), r"No space left on device", code=1)


# ------------------------------------------------------------------ the runner


def _snapshot(root: Path, full: bool = True) -> dict[str, tuple[object, ...]]:
    out: dict[str, tuple[object, ...]] = {}
    for p in sorted(root.rglob("*")):
        st = p.lstat()
        if p.is_symlink():
            out[str(p)] = ("link", os.readlink(p))
        elif p.is_file():
            digest = hashlib.sha256(p.read_bytes()).hexdigest() if full else st.st_mtime_ns
            out[str(p)] = ("file", st.st_size, digest, st.st_mode)
        else:
            out[str(p)] = ("other", st.st_mode)
    return out


@pytest.mark.parametrize("name", sorted(CASES))
def test_bad_input(
    name: str,
    tmp_path: Path,
    orchard: dict[str, Path],
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    env = Env(tmp_path, orchard, monkeypatch)
    exp = CASES[name](env)
    if exp.before_work:
        import treeloc.io.stream
        import treeloc.io.survey
        import treeloc.simulate

        def no_work(*_a: object, **_k: object) -> None:
            raise AssertionError("work started before the outputs were checked")

        monkeypatch.setattr(treeloc.io.survey, "load_survey", no_work)
        monkeypatch.setattr(treeloc.io.stream, "open_stream", no_work)  # treeloc map
        monkeypatch.setattr(treeloc.simulate, "simulate", no_work)
    before = _snapshot(tmp_path), _snapshot(orchard["root"], full=False)
    capsys.readouterr()
    code = main(exp.argv)
    out, err = capsys.readouterr()
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert "Traceback" not in err + out, err
    assert len(lines) == 1, err
    line = lines[0]
    assert code == exp.code, line
    assert line.startswith(exp.prefix), line
    assert exp.names in line, line
    assert re.search(exp.says, line), line
    assert "np.float64" not in line and "np.int64" not in line, line
    if exp.prefix == "treeloc: error: ":
        assert "treeloc" not in out or not out.strip(), out  # nothing but the error
    after = _snapshot(tmp_path), _snapshot(orchard["root"], full=False)
    assert after == before, "files were created, changed or removed"
    if exp.extra_check is not None:
        exp.extra_check()


def test_the_corpus_is_large() -> None:
    assert len(CASES) >= 100, len(CASES)
