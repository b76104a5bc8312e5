"""Shared fixtures: numba's cache in a temp dir; a small simulated orchard (map, repeat and
reverse surveys, and the map of the first) built once per session."""

from __future__ import annotations

import os
import tempfile

os.environ.setdefault("NUMBA_CACHE_DIR", os.path.join(tempfile.gettempdir(), "treeloc-numba-cache"))
os.environ.setdefault("MPLBACKEND", "Agg")

from pathlib import Path  # noqa: E402

import pytest  # noqa: E402


@pytest.fixture(scope="session")
def orchard(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    from typer.testing import CliRunner

    from treeloc.cli import app
    from treeloc.simulate import Scenario, simulate, write_survey

    root = tmp_path_factory.mktemp("orchard")
    out = {}
    for scenario, seed in (("map", 0), ("repeat", 1), ("reverse", 2)):
        out[scenario] = write_survey(
            root / scenario,
            simulate(Scenario(scenario), orchard_seed=3, seed=seed, small=True, rate_hz=15.0),
        )
    res = CliRunner().invoke(app, ["map", str(out["map"]), "-o", str(root / "map.gpkg"), "--quiet"])
    assert res.exit_code == 0, res.output
    out["gpkg"] = root / "map.gpkg"
    out["root"] = root
    return out


#: modules the fork server imports once, so each forked command costs only its own work
_PRELOAD = [
    "treeloc.cli",
    "treeloc.app",
    "treeloc.pipeline",
    "treeloc.calibration",
    "treeloc.io.survey",
    "treeloc.io.mapfile",
    "treeloc.io.export",
    "treeloc.simulate",
    "laspy",
    "pyogrio",
    "shapely",
    "pyproj",
]


def _forked_child(
    argv: list[str],
    kill_at: str | None,
    env: dict[str, str],
    likelihood: bytes | None,
    no_exchange: bool,
) -> None:
    """Body of a forked command: set the kill point, run ``treeloc.cli.main``, exit with it."""
    code = 99
    try:
        import pickle

        from treeloc.cli import main
        from treeloc.io import atomic

        os.environ.update(env)
        if kill_at is not None:
            os.environ["TREELOC_KILL_AT"] = kill_at
        if likelihood is not None:  # the default L(d) is the same for every map: computed once
            import treeloc.calibration
            import treeloc.treemap

            lik = pickle.loads(likelihood)
            treeloc.treemap.default_match_likelihood = lambda *a, **k: lik  # type: ignore[assignment]
            treeloc.calibration.default_match_likelihood = lambda *a, **k: lik  # type: ignore[assignment]
        if no_exchange:  # as on systems without renameat2(RENAME_EXCHANGE)
            atomic._rename_exchange = lambda a, b: False  # type: ignore[assignment]
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, 1)
        os.dup2(devnull, 2)
        code = main(argv)
    finally:
        os._exit(code)


@pytest.fixture(scope="session")
def forked() -> object:
    """``run(argv, kill_at=None, no_exchange=False) -> exit status`` (minus the signal that
    ended it: -9 for SIGKILL) of ``treeloc.cli.main(argv)`` in a child of a fork server.

    Fault tests use it to kill commands at the named points of :mod:`treeloc.io.atomic` (and
    any point another module adds with ``kill_point``): ``kill_at="NAME"`` or ``"NAME:N"``.
    The server has imported treeloc and its libraries but run nothing (a forked copy of a
    process whose thread pools, such as lazrs' decompressors, were started would deadlock).
    """
    import multiprocessing
    import pickle

    from treeloc.likelihood import default_match_likelihood

    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(_PRELOAD)
    likelihood = pickle.dumps(default_match_likelihood())

    def run(
        argv: list[str],
        kill_at: str | None = None,
        no_exchange: bool = False,
        timeout_s: float = 300.0,
    ) -> int:
        env = {k: v for k, v in os.environ.items() if k.startswith(("NUMBA_", "TREELOC_"))}
        proc = ctx.Process(
            target=_forked_child, args=(list(argv), kill_at, env, likelihood, no_exchange)
        )
        proc.start()
        proc.join(timeout_s)
        if proc.is_alive():
            proc.kill()
            proc.join()
            raise TimeoutError(f"treeloc {' '.join(argv)} did not finish in {timeout_s} s")
        assert proc.exitcode is not None
        return proc.exitcode

    return run
