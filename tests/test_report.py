"""The report opens in a real browser (headless Chromium): it renders, its JavaScript runs
without error, and #n-plants shows the map's count; `treeloc plot` draws a user's data."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest
from typer.testing import CliRunner

from treeloc.cli import app

runner = CliRunner()
CHROMIUM = shutil.which("chromium") or (
    "/usr/bin/chromium" if Path("/usr/bin/chromium").exists() else None
)
FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--disable-quic",
]


@pytest.fixture(scope="module")
def report(orchard: dict[str, Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("report")
    matches = out / "m.csv"
    assert (
        runner.invoke(
            app,
            [
                "localise",
                str(orchard["repeat"]),
                "-m",
                str(orchard["gpkg"]),
                "-o",
                str(matches),
                "-q",
            ],
        ).exit_code
        == 0
    )
    page = out / "report.html"
    res = runner.invoke(
        app,
        [
            "report",
            str(orchard["gpkg"]),
            "--matches",
            str(matches),
            "--survey",
            str(orchard["map"]),
            "-o",
            str(page),
            "-q",
        ],
    )
    assert res.exit_code == 0, res.output
    return page


def _n_features(gpkg: Path) -> int:
    import sqlite3

    with sqlite3.connect(gpkg) as conn:
        return int(conn.execute("SELECT COUNT(*) FROM trees").fetchone()[0])


def test_report_is_self_contained(report: Path, orchard: dict[str, Path]) -> None:
    text = report.read_text()
    assert f'id="n-plants">{_n_features(orchard["gpkg"])}<' in text
    # nothing is loaded from elsewhere: no external src/href
    assert not re.search(r'(src|href)="(https?:)?//', text)
    assert text.count("<svg") >= 3 and "data:image/png;base64," in text


@pytest.mark.skipif(
    CHROMIUM is None, reason="no Chromium on this machine (apt-get install chromium)"
)
def test_report_renders_in_headless_chromium(
    report: Path, orchard: dict[str, Path], tmp_path: Path
) -> None:
    profile = tmp_path / "profile"
    url = report.resolve().as_uri()
    dom = subprocess.run(
        [
            CHROMIUM,
            *FLAGS,
            f"--user-data-dir={profile}",
            "--enable-logging=stderr",
            "--v=0",
            "--dump-dom",
            url,
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert dom.returncode == 0, dom.stderr[-2000:]
    # the inline script ran to its end (it marks the body) and raised nothing
    assert 'data-ready="1"' in dom.stdout
    assert not re.search(r"Uncaught|CONSOLE\(\d+\)].*[Ee]rror", dom.stderr), dom.stderr[-2000:]
    n = int(re.search(r'id="n-plants">(\d+)<', dom.stdout).group(1))  # type: ignore[union-attr]
    assert n == _n_features(orchard["gpkg"])
    shot = Path(__file__).resolve().parent / "artifacts" / "report.png"
    shot.parent.mkdir(exist_ok=True)
    res = subprocess.run(
        [
            CHROMIUM,
            *FLAGS,
            f"--user-data-dir={profile}-2",
            "--window-size=1400,2000",
            f"--screenshot={shot}",
            url,
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 0 and shot.stat().st_size > 10_000


def test_plot_commands_on_a_converted_survey(orchard: dict[str, Path], tmp_path: Path) -> None:
    # a survey given as POINTS -t TRAJECTORY in another folder (not the simulator's layout)
    shutil.copyfile(orchard["repeat"] / "points.laz", tmp_path / "cloud.laz")
    shutil.copyfile(orchard["repeat"] / "trajectory.csv", tmp_path / "poses.csv")
    side = tmp_path / "side.png"
    res = runner.invoke(
        app,
        [
            "plot",
            "points",
            str(tmp_path / "cloud.laz"),
            "-t",
            str(tmp_path / "poses.csv"),
            "--row",
            "0",
            "-o",
            str(side),
        ],
    )
    assert res.exit_code == 0, res.output
    row = tmp_path / "row.svg"
    assert (
        runner.invoke(
            app, ["plot", "row", str(orchard["gpkg"]), "--row", "0", "-o", str(row)]
        ).exit_code
        == 0
    )
    assert side.stat().st_size > 5000 and row.read_text().lstrip().startswith("<?xml")
    bad = runner.invoke(
        app, ["plot", "row", str(orchard["gpkg"]), "--row", "999", "-o", str(tmp_path / "x.png")]
    )
    assert bad.exit_code == 2 and "no row pass 999" in bad.output


def test_report_and_plot_points_take_the_survey_options(tmp_path: Path) -> None:
    """--survey is read with the survey options of every command (-t, --sensor-side, bag
    options): a left-looking survey's side views need --sensor-side left (before: no option)."""
    from treeloc.simulate import Scenario, simulate, write_survey

    left = write_survey(
        tmp_path / "left",
        simulate(Scenario.REPEAT, orchard_seed=3, seed=1, small=True, rate_hz=6.0, sensor_side=-1),
    )
    gpkg = tmp_path / "m.gpkg"
    res = runner.invoke(app, ["map", str(left), "-o", str(gpkg), "--sensor-side", "left", "-q"])
    assert res.exit_code == 0, res.output
    pages = {}
    for name, extra in (("plain", []), ("left", ["--survey", str(left), "--sensor-side", "left"])):
        pages[name] = tmp_path / f"{name}.html"
        res = runner.invoke(app, ["report", str(gpkg), "-o", str(pages[name]), "-q", *extra])
        assert res.exit_code == 0, res.output
    n_plain, n_left = (p.read_text().count("<figure>") for p in pages.values())
    assert n_left >= n_plain + 2  # a side view of each of the two passes
    png = tmp_path / "side.png"
    res = runner.invoke(
        app, ["plot", "points", str(left), "--row", "0", "--sensor-side", "left", "-o", str(png)]
    )
    assert res.exit_code == 0, res.output
    assert png.stat().st_size > 1000
