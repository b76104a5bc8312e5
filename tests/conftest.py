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
        out[scenario] = write_survey(root / scenario, simulate(Scenario(scenario), orchard_seed=3, seed=seed, small=True, rate_hz=15.0))
    res = CliRunner().invoke(app, ["map", str(out["map"]), "-o", str(root / "map.gpkg"), "--quiet"])
    assert res.exit_code == 0, res.output
    out["gpkg"] = root / "map.gpkg"
    out["root"] = root
    return out
