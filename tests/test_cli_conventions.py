"""Command-line conventions: -v/-vv/--debug/-q through logging, --json summaries, examples in
every --help, shell completion, the progress bar only on a terminal."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
import typer
from typer.testing import CliRunner

from treeloc.cli import app, main

ROOT = Path(__file__).resolve().parents[1]
runner = CliRunner()


def _commands(group: object, path: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    """Every leaf command of the click tree, as its argv path."""
    out = []
    for name, cmd in sorted(getattr(group, "commands", {}).items()):
        if getattr(cmd, "commands", None):
            out += _commands(cmd, (*path, name))
        else:
            out.append((*path, name))
    return out


COMMANDS = _commands(typer.main.get_command(app))


def test_the_command_tree_is_the_expected_one() -> None:
    names = {" ".join(c) for c in COMMANDS}
    assert {"map", "localise", "update", "batch", "plot row", "config show", "completion"} <= names


@pytest.mark.parametrize("command", COMMANDS, ids=" ".join)
def test_every_help_ends_with_examples_of_that_command(command: tuple[str, ...]) -> None:
    res = runner.invoke(app, [*command, "--help"])
    assert res.exit_code == 0, res.output
    assert "examples:" in res.output
    shown = [ln.strip() for ln in res.output.split("examples:", 1)[1].splitlines()]
    cmd = typer.main.get_command(app)
    for name in command:
        cmd = cmd.commands[name]  # type: ignore[attr-defined]
    examples = [ln.strip() for ln in (cmd.epilog or "").splitlines()[2:]]
    assert examples and all(ex in shown for ex in examples), res.output  # each on one line
    assert any(ex.startswith(f"treeloc {' '.join(command)} ") for ex in examples)
    if command != ("completion",):
        for opt in ("--verbose", "--debug", "--quiet"):
            assert opt in res.output, (command, opt)


def _localise(orchard: dict[str, Path], out: Path, *extra: str) -> object:
    args = ["localise", str(orchard["repeat"]), "-m", str(orchard["gpkg"]), "-o", str(out)]
    return runner.invoke(app, [*args, "--overwrite", *extra])


def test_log_levels_follow_v_vv_and_q(orchard: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "m.csv"
    default = _localise(orchard, out)
    assert default.exit_code == 0, default.output
    assert default.stderr == ""  # stages are not shown by default
    assert default.stdout.startswith(f"{out}: ")  # the summary, as before

    v = _localise(orchard, out, "-v")
    assert v.exit_code == 0, v.output
    for stage in ("reading the map", "reading survey", "segmenting", "localising", "writing"):
        assert f"treeloc: {stage}" in v.stderr, v.stderr
    assert "debug:" not in v.stderr
    assert v.stdout.split("; ")[:-1] == default.stdout.split("; ")[:-1]  # same summary

    vv = runner.invoke(app, ["-v", *_localise_args(orchard, out), "-v"])  # root and command -v
    assert vv.exit_code == 0, vv.output
    assert re.search(r"treeloc: debug: pass 0: [\d.]+ m, gear [+-]1, \d+ points", vv.stderr)

    dbg = _localise(orchard, out, "--debug")
    assert re.search(r"treeloc: debug: \[ *[\d.]+ s treeloc\.pipeline\] pass 0", dbg.stderr)

    q = _localise(orchard, out, "-q", "-v")  # -q wins: errors only
    assert q.exit_code == 0 and q.stdout == "" and q.stderr == ""
    rq = runner.invoke(app, ["-q", *_localise_args(orchard, out)])
    assert rq.exit_code == 0 and rq.stdout == "" and rq.stderr == ""


def _localise_args(orchard: dict[str, Path], out: Path) -> list[str]:
    m, r = str(orchard["gpkg"]), str(orchard["repeat"])
    return ["localise", r, "-m", m, "-o", str(out), "--overwrite"]


def test_errors_still_show_under_q(orchard: dict[str, Path], tmp_path: Path) -> None:
    res = runner.invoke(app, ["history", str(tmp_path / "none.gpkg"), "-o", "-", "-q"])
    assert res.exit_code == 2
    assert res.stderr.startswith("treeloc: error: ") and res.stderr.count("\n") == 1


def test_warnings_and_gdal_warnings_are_log_records(
    orchard: dict[str, Path],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capfd: pytest.CaptureFixture[str],
) -> None:
    import treeloc.app

    def warn(*_a: object, **_k: object) -> str:
        # as pyogrio raises GDAL's warnings: a RuntimeWarning from inside pyogrio
        warnings.warn_explicit(
            "driver GPKG does not support open option X",
            RuntimeWarning,
            "/site-packages/pyogrio/core.py",
            320,
        )
        warnings.warn("something odd", UserWarning, stacklevel=1)
        return "done"

    monkeypatch.setattr(treeloc.app, "run_history", warn)
    argv = ["history", str(orchard["gpkg"]), "-o", str(tmp_path / "h.csv")]
    with warnings.catch_warnings():
        warnings.simplefilter("always")
        assert main(argv) == 0
        err = capfd.readouterr().err
        assert (
            "treeloc: warning: RuntimeWarning: driver GPKG does not support open option X\n" in err
        )
        assert "treeloc: warning: UserWarning: something odd\n" in err
        assert main([*argv, "-q"]) == 0
        assert capfd.readouterr().err == ""
        assert main([*argv, "--debug"]) == 0
        assert "[" in capfd.readouterr().err.split("treeloc.gdal")[0]


def test_debug_shows_the_traceback_of_an_internal_error(
    orchard: dict[str, Path],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capfd: pytest.CaptureFixture[str],
) -> None:
    import treeloc.app

    def boom(*_a: object, **_k: object) -> None:
        raise RuntimeError("a bug")

    monkeypatch.setattr(treeloc.app, "run_history", boom)
    monkeypatch.delenv("TREELOC_DEBUG", raising=False)
    argv = ["history", str(orchard["gpkg"]), "-o", str(tmp_path / "h.csv")]
    assert main(argv) == 1
    err = capfd.readouterr().err
    assert (
        err.startswith("treeloc: error: internal error: RuntimeError: a bug")
        and err.count("\n") == 1
    )
    for where in (["--debug", *argv], [*argv, "--debug"]):  # root or command option
        with pytest.raises(RuntimeError, match="a bug"):
            main(where)


def _keys_documented(command: str) -> set[str]:
    text = (ROOT / "docs" / "formats.md").read_text().split("### `--json` summaries", 1)[1]
    item = re.search(rf"^- `{command}`: (.*?)(?=^- `|\n\n)", text, flags=re.M | re.S)
    assert item is not None, command
    return set(re.findall(r"[a-z_]+", " ".join(re.findall(r"`([^`]*)`", item.group(1)))))


def _json(res: object, command: str) -> dict[str, object]:
    assert res.exit_code in (0, 1), res.output  # type: ignore[attr-defined]
    d = json.loads(res.stdout)  # type: ignore[attr-defined]  # stdout is JSON alone
    assert d["command"] == command
    missing = set(d) - {"command"} - _keys_documented(command)
    assert not missing, f"{command}: keys not in docs/formats.md: {missing}"
    return d  # type: ignore[no-any-return]


def test_json_summaries_parse_and_have_the_documented_keys(
    orchard: dict[str, Path], tmp_path: Path
) -> None:
    gpkg = tmp_path / "map.gpkg"
    d = _json(runner.invoke(app, ["map", str(orchard["map"]), "-o", str(gpkg), "--json"]), "map")
    assert d["output"] == str(gpkg) and d["n_trees"] > 10 and d["n_small"] <= d["n_trees"]
    assert {"n_passes", "n_points", "seconds", "read_seconds"} <= set(d)

    out = tmp_path / "m.csv"
    d = _json(_localise(orchard, out, "--json", "--poses", str(tmp_path / "p.csv")), "localise")
    assert d["mode"] == "offline" and d["direction"] == "known" and d["n_poses"] > 0
    assert 0 <= d["n_confident"] <= d["n_trees"] and d["poses"] == str(tmp_path / "p.csv")

    d = _json(runner.invoke(app, ["update", str(gpkg), str(orchard["repeat"]), "--json"]), "update")
    assert d["survey_id"] == 1 and d["n_observed"] > 0 and d["forced"] is False

    res = runner.invoke(app, ["history", str(gpkg), "-o", str(tmp_path / "h.csv"), "--json"])
    d = _json(res, "history")
    assert d["n_surveys"] == 2 and d["plant"] is None

    d = _json(runner.invoke(app, ["info", str(orchard["repeat"]), "--json"]), "info")
    assert d["n_points"] > 0 and d["problem"] is None and d["sensor_side"] == "right"
    assert len(d["extent_m"]["x"]) == 2 and d["trajectory_form"] == "CSV (yaw)"

    bad = tmp_path / "nothing"
    bad.mkdir()
    res = runner.invoke(
        app,
        [
            "batch",
            "update",
            str(orchard["reverse"]),
            str(bad),
            "-m",
            str(gpkg),
            "-o",
            str(tmp_path / "b"),
            "--json",
        ],
    )
    d = _json(res, "batch")
    assert res.exit_code == 1 and (d["n_ok"], d["n_failed"], d["exit_code"]) == (1, 1, 1)
    assert [o["status"] for o in d["outcomes"]] == ["ok", "error"]


def test_json_cannot_share_stdout_with_a_csv(orchard: dict[str, Path]) -> None:
    res = runner.invoke(app, ["history", str(orchard["gpkg"]), "-o", "-", "--json"])
    assert res.exit_code == 2 and res.stdout == ""
    assert res.stderr.startswith("treeloc: error: --json: ")


def test_info_json_describes_a_survey_it_cannot_read(tmp_path: Path) -> None:
    (tmp_path / "s").mkdir()
    (tmp_path / "s" / "points.laz").write_bytes(b"not a las file")
    (tmp_path / "s" / "trajectory.csv").write_text("time,x,y,z,roll,pitch,yaw\n0,0,0,0,0,0,0\n")
    res = runner.invoke(app, ["info", str(tmp_path / "s"), "--json"])
    assert res.exit_code == 2
    d = json.loads(res.stdout)
    assert d["problem"] and d["survey"] == str(tmp_path / "s")


def test_completion_script_and_completions() -> None:
    res = runner.invoke(app, ["completion", "bash"])
    assert res.exit_code == 0 and "_TREELOC_COMPLETE=complete_bash" in res.stdout
    assert "complete -o default -F _treeloc_completion treeloc" in res.stdout
    for shell in ("zsh", "fish"):
        assert "_TREELOC_COMPLETE" in runner.invoke(app, ["completion", shell]).stdout

    def complete(words: str) -> list[str]:
        env = {
            **os.environ,
            "_TREELOC_COMPLETE": "complete_bash",
            "COMP_WORDS": words,
            "COMP_CWORD": str(len(words.split()) - (0 if words.endswith(" ") else 1)),
        }
        code = "import sys; from treeloc.cli import main; sys.exit(main(sys.argv[1:]))"
        out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
        return out.stdout.split()

    assert complete("treeloc lo") == ["localise"]
    assert complete("treeloc localise --mode ") == ["online", "offline"]
    assert "--json" in complete("treeloc map --j")


def test_completion_works_in_bash() -> None:
    bash, exe = shutil.which("bash"), Path(sys.executable).parent / "treeloc"
    if bash is None or not exe.exists():
        pytest.skip("needs bash and the installed treeloc script")
    script = (
        'eval "$(treeloc completion bash)"; COMP_WORDS=(treeloc batch lo); COMP_CWORD=2; '
        '_treeloc_completion treeloc; echo "${COMPREPLY[*]}"'
    )
    env = {**os.environ, "PATH": f"{exe.parent}{os.pathsep}{os.environ['PATH']}"}
    out = subprocess.run([bash, "-c", script], env=env, capture_output=True, text=True, timeout=60)
    assert out.stdout.split() == ["localise"], out.stderr


def test_progress_bar_only_on_a_terminal(monkeypatch: pytest.MonkeyPatch) -> None:
    import io

    from treeloc import _cli_log, cli

    class Tty(io.StringIO):
        def isatty(self) -> bool:
            return True

    _cli_log.configure()
    monkeypatch.setattr(sys, "stderr", io.StringIO())
    assert cli._progress() is None
    monkeypatch.setattr(sys, "stderr", Tty())
    bar = cli._progress()
    assert bar is not None and list(bar(range(3), "row passes", 3)) == [0, 1, 2]
    _cli_log.configure(quiet=True)
    assert cli._progress() is None
    _cli_log.configure()


def test_experiment_help_names_every_experiment() -> None:
    from treeloc.experiments import ExperimentName

    cmd = typer.main.get_command(app).commands["experiment"]  # type: ignore[attr-defined]
    name_help = next(p.help for p in cmd.params if p.name == "name") or ""
    assert all(n.value in name_help for n in ExperimentName), name_help
