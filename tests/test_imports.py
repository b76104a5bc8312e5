"""Imports without pyproj (:mod:`treeloc._imports`): left out while laspy and pyogrio import,
importable as ever after; the console map of a LAZ survey never imports it."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np


def _run(probe: str) -> list[str]:
    res = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    return res.stdout.split()


def test_laspy_and_pyogrio_import_without_pyproj_which_stays_importable(tmp_path: Path) -> None:
    from treeloc.io.las import write_points

    write_points(tmp_path / "p.laz", np.zeros((10, 3)), np.arange(10.0))
    probe = (
        "import sys\n"
        "from treeloc._imports import import_without_pyproj\n"
        "laspy = import_without_pyproj('laspy')\n"
        "import_without_pyproj('pyogrio.raw')\n"
        "print('pyproj' in sys.modules)\n"
        f"print(laspy.read({str(tmp_path / 'p.laz')!r}).header.point_count)\n"
        "import pyproj\n"
        "print(pyproj.CRS.from_user_input('EPSG:32754').to_epsg())\n"
    )
    assert _run(probe) == ["False", "10", "32754"]


def test_with_pyproj_imported_already_the_import_is_ordinary() -> None:
    probe = (
        "import sys, pyproj\n"
        "from treeloc._imports import import_without_pyproj\n"
        "import_without_pyproj('laspy')\n"
        "import laspy.vlrs.geotiff as g\n"
        "print(g.pyproj is pyproj)\n"
    )
    assert _run(probe) == ["True"]


def test_the_console_map_of_a_laz_survey_imports_no_pyproj(tmp_path: Path) -> None:
    from treeloc.simulate import Scenario, simulate, write_survey

    survey = write_survey(
        tmp_path / "s", simulate(Scenario.MAP, orchard_seed=3, seed=0, small=True, rate_hz=15.0)
    )
    output = tmp_path / "m.gpkg"
    probe = (
        "import atexit, sys\n"
        "atexit.register(lambda: print('pyproj', 'pyproj' in sys.modules))\n"
        "import treeloc._entry as e\n"
        f"sys.argv = ['treeloc', '-q', 'map', {str(survey)!r}, '-o', {str(output)!r}]\n"
        "e.main()\n"
    )
    assert _run(probe)[-2:] == ["pyproj", "False"]
    assert output.is_file()
