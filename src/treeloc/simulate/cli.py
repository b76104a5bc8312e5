"""``treeloc simulate``: the typer command (registered by the lead in ``treeloc.cli``).

Imports stay light here (typer, enum, pathlib); numpy/numba load inside the command.
"""

from __future__ import annotations

from enum import StrEnum
from pathlib import Path
from typing import Annotated

import typer

from treeloc import _cli_log
from treeloc._cli_log import DebugOpt, QuietOpt, VerboseOpt


class ScenarioChoice(StrEnum):
    map = "map"
    repeat = "repeat"
    reverse = "reverse"
    kidnap = "kidnap"
    dense = "dense"
    stopreverse = "stopreverse"
    crowded = "crowded"


#: largest range noise the command accepts (m); beyond it the points no longer show trees
MAX_RANGE_NOISE_M = 1.0


class FormatChoice(StrEnum):
    laz = "laz"
    rosbag2 = "rosbag2"
    rosbag1 = "rosbag1"
    ply = "ply"
    pcd = "pcd"


_FORMAT_HELP = (
    "laz: points.laz + trajectory.csv; ply / pcd: points.ply / points.pcd + trajectory.csv; "
    "rosbag2: OUTDIR is a ROS 2 bag (metadata.yaml + .mcap); rosbag1: OUTDIR/survey.bag. Bags "
    "hold /scan (LaserScan, per-beam timing), /odom (Odometry, base_link) and /tf at the "
    "trajectory rate, and the scanner's mounting off base_link in /tf_static."
)

_SCENARIO_HELP = (
    "map: all row sides of the orchard (paper d1), geo-referenced; repeat: both sides of one "
    "line on another day, odometry frame with drift (paper d2-d4); reverse: one side driven in "
    "reverse gear; kidnap: starts mid-row and continues into another row; dense: a harder "
    "orchard (wider crowns, more gaps and replants, steeper slope); stopreverse: both sides of "
    "one line, then a 2 s stop and back along the last side in reverse gear; crowded: nearly all "
    "neighbouring crowns touch (~89 %), ~8 % small trees between them."
)


def simulate_cmd(
    outdir: Annotated[
        Path,
        typer.Argument(help="Folder to write the survey (see --format) and truth/ into."),
    ],
    scenario: Annotated[
        str,
        typer.Option(
            "--scenario",
            metavar="map|repeat|reverse|kidnap|dense|stopreverse|crowded",
            help=_SCENARIO_HELP,
        ),
    ] = ScenarioChoice.map.value,
    seed: Annotated[
        int,
        typer.Option(
            "--seed", help="Survey seed: speed profile, wobble, noise, the day's tree changes."
        ),
    ] = 0,
    orchard_seed: Annotated[
        int,
        typer.Option(
            "--orchard-seed",
            help="Orchard seed: trees, tree ids, terrain, geo-reference (shared by all scenarios).",
        ),
    ] = 0,
    small: Annotated[
        bool, typer.Option("--small", help="A tiny orchard (4 lines x 10 positions) for tests.")
    ] = False,
    rate_hz: Annotated[
        float | None,
        typer.Option("--rate-hz", help="Scan rate in Hz, at most 75 (default 20; 6 with --small)."),
    ] = None,
    angular_resolution_deg: Annotated[
        float,
        typer.Option(
            "--angular-resolution-deg", help="Angle between the rays of a scan: 0.5 or 1 degree."
        ),
    ] = 1.0,
    range_noise_m: Annotated[
        float, typer.Option("--range-noise-m", help="Range noise standard deviation (m).")
    ] = 0.02,
    format: Annotated[
        str, typer.Option("--format", metavar="laz|rosbag2|rosbag1|ply|pcd", help=_FORMAT_HELP)
    ] = FormatChoice.laz.value,
    bag_storage: Annotated[
        str,
        typer.Option("--bag-storage", metavar="mcap|sqlite3", help="Storage of a rosbag2 survey."),
    ] = "mcap",
    sensor_side: Annotated[
        str,
        typer.Option(
            "--sensor-side", metavar="right|left", help="Side of the vehicle the LiDAR looks to."
        ),
    ] = "right",
    changes: Annotated[
        int,
        typer.Option(
            "--changes",
            metavar="K",
            help="A later day: K grown trees removed (gaps or dead stumps) and K young trees "
            "planted in gaps since the map day, the same for every scenario of the orchard seed "
            "(on the line the repeat survey scans); truth/changes.csv says which.",
        ),
    ] = 0,
    curve_radius_m: Annotated[
        float | None,
        typer.Option(
            "--curve-radius-m",
            help="Bend the lines into arcs of this radius (m, at least 50; negative bends the "
            "other way). Default: straight lines.",
        ),
    ] = None,
    terrain: Annotated[
        str,
        typer.Option(
            "--terrain", metavar="gentle|rolling", help="gentle slope, or rolling hills of 1-2 m."
        ),
    ] = "gentle",
    trees: Annotated[
        str,
        typer.Option(
            "--trees",
            metavar="simple|individual",
            help="simple: crowns of a few foliage clumps (the README's numbers); individual: "
            "every tree its own (leaders, sub-crowns, lean, forks, dead limbs, cuts, hedging, "
            "low branches), as varied as real trees.",
        ),
    ] = "simple",
    overwrite: Annotated[
        bool,
        typer.Option(
            "--overwrite", help="Replace the survey files of a non-empty OUTDIR (others are kept)."
        ),
    ] = False,
    quiet: QuietOpt = False,
    verbose: VerboseOpt = 0,
    debug: DebugOpt = False,
) -> None:
    """Simulate an orchard LiDAR survey (vertical 2D LiDAR on the vehicle's side) with ground
    truth."""
    import math

    from treeloc.errors import InputError
    from treeloc.io.atomic import check_output_dir

    # one-line errors: treeloc's main turns an InputError into a single line and exit 2
    choices = [c.value for c in ScenarioChoice]
    if scenario not in choices:
        raise InputError(
            "--scenario", f"unknown scenario {scenario!r} (choose one of {', '.join(choices)})"
        )
    formats = [c.value for c in FormatChoice]
    if format not in formats:
        raise InputError(
            "--format", f"unknown format {format!r} (choose one of {', '.join(formats)})"
        )
    if bag_storage not in ("mcap", "sqlite3"):
        raise InputError("--bag-storage", f"must be mcap or sqlite3, not {bag_storage!r}")
    for name, value in (("--seed", seed), ("--orchard-seed", orchard_seed)):
        if not 0 <= value < 2**64:
            raise InputError(name, f"must be an integer from 0 to 2^64 - 1, not {value}")
    if rate_hz is not None and not (0.0 < rate_hz <= 75.0):  # False for nan too
        raise InputError("--rate-hz", f"scan rate must be in (0, 75] Hz, not {rate_hz:g}")
    if angular_resolution_deg not in (0.5, 1.0):
        raise InputError(
            "--angular-resolution-deg", f"must be 0.5 or 1, not {angular_resolution_deg:g}"
        )
    if sensor_side not in ("right", "left"):
        raise InputError("--sensor-side", f"must be right or left, not {sensor_side!r}")
    if not (math.isfinite(range_noise_m) and 0.0 <= range_noise_m <= MAX_RANGE_NOISE_M):
        raise InputError(
            "--range-noise-m", f"must be from 0 to {MAX_RANGE_NOISE_M:g} m, not {range_noise_m:g}"
        )
    if changes < 0:
        raise InputError("--changes", f"must be a count of trees, 0 or more, not {changes}")
    if curve_radius_m is not None and not (
        math.isfinite(curve_radius_m) and abs(curve_radius_m) >= 50.0
    ):
        raise InputError(
            "--curve-radius-m", f"must be at least 50 m in magnitude, not {curve_radius_m:g}"
        )
    if terrain not in ("gentle", "rolling"):
        raise InputError("--terrain", f"must be gentle or rolling, not {terrain!r}")
    if trees not in ("simple", "individual"):
        raise InputError("--trees", f"must be simple or individual, not {trees!r}")
    check_output_dir(outdir, overwrite)  # before the simulation, not after it

    from treeloc.simulate import Scenario, simulate, summary, write_survey
    from treeloc.simulate.config import ROLLING_TERRAIN, default_orchard_config

    ocfg = default_orchard_config(Scenario(scenario), small, trees).model_copy(
        update={
            "curve_radius_m": curve_radius_m,
            **(ROLLING_TERRAIN if terrain == "rolling" else {}),
        }
    )
    try:
        sim = simulate(
            Scenario(scenario),
            orchard_seed=orchard_seed,
            seed=seed,
            small=small,
            rate_hz=rate_hz,
            angular_resolution_deg=angular_resolution_deg,
            range_noise_m=range_noise_m,
            sensor_side=1 if sensor_side == "right" else -1,
            orchard_config=ocfg,
            changes=changes,
        )
    except ValueError as exc:  # too many changes for the orchard
        raise InputError("--changes", str(exc)) from None
    write_survey(outdir, sim, overwrite=overwrite, format=format, bag_storage=bag_storage)
    if not (quiet or _cli_log.state.quiet):
        typer.echo(summary(sim))
        typer.echo(f"wrote {outdir}")
