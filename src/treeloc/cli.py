"""The ``treeloc`` command line: thin; heavy imports happen inside the commands.

Every expected failure (bad input, existing output) is one line on stderr and exit status 2.
Every command takes ``-v/--verbose`` (stages; ``-vv`` details), ``--debug`` (details and
tracebacks of internal errors) and ``-q/--quiet`` (errors only), logged through
:mod:`treeloc._cli_log`; the commands that print a summary take ``--json`` (the summary as one
JSON object on stdout, see docs/formats.md).
"""

from __future__ import annotations

import gc
import os
import sys
from collections.abc import Callable, Iterable
from enum import Enum
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, TypeVar

# One BLAS thread unless told otherwise, set before numpy loads: treeloc's parallel work is in
# its own threads and numba kernels, and each OpenBLAS loaded (numpy's, scipy's) otherwise
# starts a worker that spins ~0.1 s of CPU at every command's start.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import typer  # noqa: E402

from treeloc import __version__, _cli_log
from treeloc.errors import InputError, TreelocError
from treeloc.options import Direction, Mode, MotionModel, Transitions

if TYPE_CHECKING:
    from rich.console import Console

    from treeloc.io.survey import SurveySource

_T = TypeVar("_T")

app = typer.Typer(
    name="treeloc",
    help="Tree recognition and GPS-free localisation in orchards from 2D LiDAR.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    epilog="\nexamples:\n"
    "  treeloc demo -o demo/               # the whole job on a simulated orchard\n"
    "  treeloc map day1/ -o map.gpkg -v\n"
    "  treeloc localise day2/ -m map.gpkg -o matches.csv --json\n"
    "  treeloc COMMAND --help              # every command has examples\n"
    '  eval "$(treeloc completion bash)"   # tab completion',
)


class SensorSide(str, Enum):
    right = "right"
    left = "left"


def _fail(message: str) -> None:
    typer.echo(f"treeloc: error: {message}", err=True)
    raise typer.Exit(2)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"treeloc {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[
        bool,
        typer.Option(
            "--version", callback=_version, is_eager=True, help="Print the version and exit."
        ),
    ] = False,
    verbose: Annotated[
        int, typer.Option("--verbose", "-v", count=True, help=_cli_log.VERBOSE_HELP)
    ] = 0,
    debug: Annotated[bool, typer.Option("--debug", help=_cli_log.DEBUG_HELP)] = False,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help=_cli_log.QUIET_HELP)] = False,
) -> None:
    """Tree recognition and GPS-free localisation in orchards from 2D LiDAR."""
    from treeloc._cli_errors import debug_requested

    # once per run, at the edge; a command's own -v/-q/--debug refine it as they are parsed
    _cli_log.configure(verbose=verbose, debug=debug or debug_requested(()), quiet=quiet)


def _examples(*lines: str) -> str:
    """An ``examples:`` epilog for a command's ``--help`` (one command per line)."""
    # the leading newline keeps the indentation through typer's inspect.cleandoc
    return "\nexamples:\n" + "\n".join(f"  {line}" for line in lines)


def _command(group: typer.Typer, name: str, *examples: str) -> Callable[[Any], Any]:
    """``@group.command(name)`` with an examples epilog."""
    return group.command(name, epilog=_examples(*examples))


def _progress() -> Callable[[Iterable[_T], str, int | None], Iterable[_T]] | None:
    """A ``progress(iterable, label, total)`` wrapper showing a rich bar on stderr, or None
    (``-q``, or stderr not a terminal)."""
    if _cli_log.state.quiet or not sys.stderr.isatty():
        return None
    from rich.progress import track

    def wrap(it: Iterable[_T], label: str, total: int | None) -> Iterable[_T]:
        return track(it, description=label, total=total, transient=True, console=_console())

    return wrap


def _console() -> Console:
    from rich.console import Console

    return Console(stderr=True)


def _emit_json(command: str, summary: Any, **extra: Any) -> None:
    """``--json``: the command's summary as one JSON object on stdout (docs/formats.md)."""
    import json

    from treeloc.app import summary_dict

    typer.echo(json.dumps({"command": command, **summary_dict(summary), **extra}, indent=2))


def _json_needs_stdout(json_out: bool, *outputs: Path | None) -> None:
    """``--json`` and an output on stdout (``-``) cannot share it."""
    if json_out and any(o is not None and str(o) == "-" for o in outputs):
        raise InputError("--json", "stdout holds the CSV (-): write it to a file, or drop --json")


ConfigOpt = Annotated[
    Path | None,
    typer.Option(
        "--config", help="JSON or YAML file of pipeline settings (see `treeloc config show`)."
    ),
]
SetOpt = Annotated[
    list[str] | None,
    typer.Option(
        "--set",
        metavar="SECTION.KEY=VALUE",
        help="Override one setting, e.g. --set segmentation.gap_min_m=0.8 (repeatable).",
    ),
]
QuietOpt = _cli_log.QuietOpt
VerboseOpt = _cli_log.VerboseOpt
DebugOpt = _cli_log.DebugOpt
JsonOpt = Annotated[
    bool,
    typer.Option(
        "--json",
        help="Print the summary as one JSON object on stdout (keys: docs/formats.md); "
        "progress and log lines stay on stderr.",
    ),
]

# --- the survey and the options that say how to read it (every command taking a SURVEY) ---
SurveyArg = Annotated[
    Path,
    typer.Argument(
        help="A survey: a folder (points.laz/.las/.ply/.pcd + trajectory.csv), a points file with "
        "-t, a ROS 2 bag folder or a ROS 1 .bag."
    ),
]
TrajOpt = Annotated[
    Path | None,
    typer.Option(
        "-t",
        "--trajectory",
        help="Trajectory (CSV with yaw or qx,qy,qz,qw, or TUM), when SURVEY names a points file.",
    ),
]
SideOpt = Annotated[
    SensorSide | None,
    typer.Option(
        "--sensor-side",
        help="Side the LiDAR looks to (default: from a bag's mounting, else right).",
    ),
]
ScanTopicOpt = Annotated[
    str | None,
    typer.Option(
        "--scan-topic", help="Bag: the LaserScan/PointCloud2 topic (default: the only one)."
    ),
]
OdomTopicOpt = Annotated[
    str | None,
    typer.Option(
        "--odom-topic",
        help="Bag: the Odometry (or TFMessage) topic (default: the only Odometry, else /tf).",
    ),
]
ExtrinsicOpt = Annotated[
    str | None,
    typer.Option(
        "--extrinsic",
        metavar="x,y,z,roll,pitch,yaw",
        help="Bag: the scanner's pose in the body frame (m, rad, R = Rz Ry Rx), replacing "
        "/tf_static.",
    ),
]


SURVEY_OPTIONS = ("scan_topic", "odom_topic", "extrinsic", "sensor_side")
"""The :class:`treeloc.io.survey.SurveySource` fields a survey's options set (not its paths)."""


def survey_source(
    survey: Path,
    trajectory: Path | None = None,
    sensor_side: SensorSide | None = None,
    scan_topic: str | None = None,
    odom_topic: str | None = None,
    extrinsic: str | None = None,
) -> SurveySource:
    """The :class:`treeloc.io.survey.SurveySource` of a command's survey argument and options."""
    from treeloc.io.survey import SurveySource, parse_extrinsic

    side = None if sensor_side is None else (1 if sensor_side is SensorSide.right else -1)
    return SurveySource(
        survey,
        trajectory,
        scan_topic,
        odom_topic,
        None if extrinsic is None else parse_extrinsic(extrinsic),
        side,
    )


@_command(
    app,
    "map",
    "treeloc map day1/ -o map.gpkg",
    "treeloc map points.laz -t trajectory.csv -o map.gpkg --crs EPSG:32754",
    "treeloc map run.bag --scan-topic /scan -o map.gpkg -v",
    "treeloc map day1/ -o map.gpkg --set segmentation.gap_min_m=0.8 --json",
)
def map_cmd(
    survey: SurveyArg,
    output: Annotated[Path, typer.Option("-o", "--output", help="The map GeoPackage to write.")],
    trajectory: TrajOpt = None,
    config: ConfigOpt = None,
    overrides: SetOpt = None,
    crs: Annotated[
        str | None,
        typer.Option("--crs", help="CRS of the survey frame, e.g. EPSG:32754 (default: unset)."),
    ] = None,
    sensor_side: SideOpt = None,
    scan_topic: ScanTopicOpt = None,
    odom_topic: OdomTopicOpt = None,
    extrinsic: ExtrinsicOpt = None,
    overwrite: Annotated[
        bool, typer.Option("--overwrite", help="Replace an existing map.")
    ] = False,
    quiet: QuietOpt = False,
    json_out: JsonOpt = False,
    verbose: VerboseOpt = 0,
    debug: DebugOpt = False,
) -> None:
    """Map a survey: row passes, 0.2 m slices, HSMM segmentation, one tree per segment ->
    GeoPackage."""
    from treeloc.io._laz_child import prelaunched

    # A LAZ survey's points are decoded from now on, while the map's modules are imported and
    # the trajectory read (nothing else is done before the checks of run_map).
    with prelaunched(survey, trajectory):
        try:
            from treeloc.app import run_map

            src = survey_source(survey, trajectory, sensor_side, scan_topic, odom_topic, extrinsic)
            summary = run_map(
                src, output, None, config, crs, None, overwrite, _progress(), overrides
            )
        except TreelocError as exc:
            _fail(str(exc))
    if json_out:
        _emit_json("map", summary)
    elif not _cli_log.state.quiet:
        typer.echo(summary)


@_command(
    app,
    "export",
    "treeloc export map.gpkg --plants plants.csv --trees trees.csv",
    "treeloc export map.gpkg --trees - | head",
)
def export_cmd(
    map_path: Annotated[
        Path, typer.Argument(metavar="MAP.gpkg", help="A map written by `treeloc map`.")
    ],
    trees: Annotated[
        Path | None,
        typer.Option("--trees", help="Write the per-side trees as CSV here (- for stdout)."),
    ] = None,
    rows: Annotated[
        Path | None, typer.Option("--rows", help="Write the row passes as CSV here (- for stdout).")
    ] = None,
    plants: Annotated[
        Path | None,
        typer.Option(
            "--plants", help="Write the plants (one per physical tree) as CSV here (- for stdout)."
        ),
    ] = None,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace existing CSVs.")] = False,
    quiet: QuietOpt = False,
    verbose: VerboseOpt = 0,
    debug: DebugOpt = False,
) -> None:
    """Export a map's trees, row passes and plants as CSV (contract columns); all outputs or
    none."""
    if trees is None and rows is None and plants is None:
        _fail("nothing to export: give --trees, --rows and/or --plants")
    try:
        from treeloc.io.atomic import with_run_json, write_all
        from treeloc.io.export import plants_csv, rows_csv, trees_csv
        from treeloc.io.mapfile import read_map
        from treeloc.io.provenance import run_record, with_provenance

        wanted = [
            (p, f)
            for p, f in ((trees, trees_csv), (rows, rows_csv), (plants, plants_csv))
            if p is not None
        ]
        for p, _ in wanted:
            with_run_json(p, overwrite)  # every output and its run.json, before reading the map
        m = read_map(map_path, history=False)
        record = run_record("export", inputs=[map_path])
        write_all(with_provenance([(p, f(m)) for p, f in wanted], record, overwrite), overwrite)
    except TreelocError as exc:
        _fail(str(exc))


@_command(
    app,
    "localise",
    "treeloc localise day2/ -m map.gpkg -o matches.csv",
    "treeloc localise day2/ -m map.gpkg -o m.csv --mode online --poses poses.csv",
    "treeloc localise day2/ -m map.gpkg -o - --direction unknown > matches.csv",
    "treeloc localise day2/ -m map.gpkg -o m.csv --json | jq .n_confident",
)
def localise_cmd(
    survey: SurveyArg,
    map_path: Annotated[
        Path, typer.Option("-m", "--map", help="The map GeoPackage to localise against.")
    ],
    output: Annotated[Path, typer.Option("-o", "--output", help="MATCHES.csv to write.")],
    trajectory: TrajOpt = None,
    mode: Annotated[
        Mode,
        typer.Option(
            "--mode", help="online: filtering (forward); offline: smoothing (forward-backward)."
        ),
    ] = Mode.OFFLINE,
    direction: Annotated[
        Direction,
        typer.Option(
            "--direction",
            help="known: the gear (forward/reverse) is read from the trajectory; unknown: either "
            "way along a row.",
        ),
    ] = Direction.KNOWN,
    start_row: Annotated[
        int | None,
        typer.Option(
            "--start-row",
            help="Map row the vehicle starts in, trusted with probability "
            "localisation.start_row_trust (default 0.999; the rest on every tree), "
            "default: anywhere (kidnapped).",
        ),
    ] = None,
    model: Annotated[
        MotionModel,
        typer.Option(
            "--model",
            help="mirrored: direction of travel is part of the state, reverse gear sees mirrored "
            "signatures (ours); paper: the paper's directed/undirected models.",
        ),
    ] = MotionModel.MIRRORED,
    transitions: Annotated[
        Transitions | None,
        typer.Option(
            "--transitions",
            help="turn: where the vehicle enters the next row is weighted by the turn's odometry "
            "against the map (ours); paper: spread evenly over every row entry. Default: turn "
            "(the config's localisation.transitions).",
        ),
    ] = None,
    config: ConfigOpt = None,
    overrides: SetOpt = None,
    sensor_side: SideOpt = None,
    scan_topic: ScanTopicOpt = None,
    odom_topic: OdomTopicOpt = None,
    extrinsic: ExtrinsicOpt = None,
    overwrite: Annotated[
        bool, typer.Option("--overwrite", help="Replace an existing output.")
    ] = False,
    quiet: QuietOpt = False,
    poses: Annotated[
        Path | None,
        typer.Option(
            "--poses",
            help="Also write POSES.csv: the vehicle's pose in the map's frame at the trajectory's "
            "times (time,x,y,yaw,std_m,...), filtered (online) or smoothed (offline).",
        ),
    ] = None,
    json_out: JsonOpt = False,
    verbose: VerboseOpt = 0,
    debug: DebugOpt = False,
) -> None:
    """Localise a survey's trees against a map by their height signatures (HMM over map trees)."""
    try:
        from treeloc.app import run_localise

        _json_needs_stdout(json_out, output)
        src = survey_source(survey, trajectory, sensor_side, scan_topic, odom_topic, extrinsic)
        summary = run_localise(
            src,
            map_path,
            output,
            None,
            mode,
            direction,
            start_row,
            config,
            None,
            overwrite,
            _progress(),
            model,
            overrides,
            poses,
            transitions,
        )
    except TreelocError as exc:
        _fail(str(exc))
    if json_out:
        _emit_json("localise", summary)
    elif not _cli_log.state.quiet:
        typer.echo(summary, err=str(output) == "-")  # with -o -, stdout holds the CSV only


@_command(
    app,
    "update",
    "treeloc update map.gpkg day2/ --changes changes.csv",
    "treeloc update map.gpkg day3.bag --changes - > changes.csv",
    "treeloc update map.gpkg day2/ --force --json",
)
def update_cmd(
    map_path: Annotated[
        Path, typer.Argument(metavar="MAP.gpkg", help="The map to update (replaced atomically).")
    ],
    survey: SurveyArg,
    changes: Annotated[
        Path | None,
        typer.Option(
            "--changes", help="Write the changes seen (missing and new plants) as CSV here."
        ),
    ] = None,
    trajectory: TrajOpt = None,
    force: Annotated[
        bool,
        typer.Option(
            "--force", help="Record a survey the map already holds (same file checksums) again."
        ),
    ] = False,
    config: ConfigOpt = None,
    overrides: SetOpt = None,
    sensor_side: SideOpt = None,
    scan_topic: ScanTopicOpt = None,
    odom_topic: OdomTopicOpt = None,
    extrinsic: ExtrinsicOpt = None,
    overwrite: Annotated[
        bool, typer.Option("--overwrite", help="Replace an existing CHANGES.csv.")
    ] = False,
    quiet: QuietOpt = False,
    json_out: JsonOpt = False,
    verbose: VerboseOpt = 0,
    debug: DebugOpt = False,
) -> None:
    """Localise a survey against the map, record its observations in the history, mark missing
    plants and add new trees."""
    try:
        from treeloc.app import run_update

        _json_needs_stdout(json_out, changes)
        src = survey_source(survey, trajectory, sensor_side, scan_topic, odom_topic, extrinsic)
        summary = run_update(
            map_path,
            src,
            changes,
            None,
            force,
            config,
            None,
            overwrite,
            _progress(),
            overrides,
        )
    except TreelocError as exc:
        _fail(str(exc))
    if json_out:
        _emit_json("update", summary)
    elif not _cli_log.state.quiet:
        typer.echo(summary, err=changes is not None and str(changes) == "-")


@_command(
    app,
    "history",
    "treeloc history map.gpkg -o history.csv",
    "treeloc history map.gpkg --plant 17 -o -",
    "treeloc history map.gpkg -o history.csv --json",
)
def history_cmd(
    map_path: Annotated[
        Path, typer.Argument(metavar="MAP.gpkg", help="A map written by `treeloc map`.")
    ],
    output: Annotated[
        Path, typer.Option("-o", "--output", help="HISTORY.csv to write (- for standard output).")
    ],
    plant: Annotated[
        int | None, typer.Option("--plant", help="Only this plant's observations.")
    ] = None,
    overwrite: Annotated[
        bool, typer.Option("--overwrite", help="Replace an existing output.")
    ] = False,
    quiet: QuietOpt = False,
    json_out: JsonOpt = False,
    verbose: VerboseOpt = 0,
    debug: DebugOpt = False,
) -> None:
    """Write the map's history: one row per observation of a tree, per survey."""
    try:
        from treeloc.app import run_history

        _json_needs_stdout(json_out, output)
        summary = run_history(map_path, output, plant, overwrite)
    except TreelocError as exc:
        _fail(str(exc))
    if json_out:
        _emit_json("history", summary)
    elif not _cli_log.state.quiet:
        typer.echo(summary, err=str(output) == "-")


@_command(
    app,
    "convert",
    "treeloc convert run.bag -o day1/",
    "treeloc convert cloud.ply -t poses.tum -o day1/ --overwrite",
)
def convert_cmd(
    survey: SurveyArg,
    output: Annotated[
        Path,
        typer.Option(
            "-o",
            "--output",
            help="Folder for points.laz and trajectory.csv (created if its parent exists).",
        ),
    ],
    trajectory: TrajOpt = None,
    sensor_side: SideOpt = None,
    scan_topic: ScanTopicOpt = None,
    odom_topic: OdomTopicOpt = None,
    extrinsic: ExtrinsicOpt = None,
    overwrite: Annotated[
        bool, typer.Option("--overwrite", help="Replace existing points.laz / trajectory.csv.")
    ] = False,
    quiet: QuietOpt = False,
    verbose: VerboseOpt = 0,
    debug: DebugOpt = False,
) -> None:
    """Write any accepted survey (bag, PLY, PCD, LAS/LAZ with any trajectory) as OUTDIR/points.laz
    + OUTDIR/trajectory.csv."""
    try:
        from treeloc.io.convert import convert_survey

        summary = convert_survey(
            survey_source(survey, trajectory, sensor_side, scan_topic, odom_topic, extrinsic),
            output,
            overwrite,
        )
    except TreelocError as exc:
        _fail(str(exc))
    if not _cli_log.state.quiet:
        typer.echo(summary)


@_command(
    app,
    "info",
    "treeloc info day1/",
    "treeloc info run.bag --scan-topic /scan",
    "treeloc info points.laz -t trajectory.csv --json",
)
def info_cmd(
    survey: SurveyArg,
    trajectory: TrajOpt = None,
    sensor_side: SideOpt = None,
    scan_topic: ScanTopicOpt = None,
    odom_topic: OdomTopicOpt = None,
    extrinsic: ExtrinsicOpt = None,
    json_out: JsonOpt = False,
    quiet: QuietOpt = False,
    verbose: VerboseOpt = 0,
    debug: DebugOpt = False,
) -> None:
    """Print what a survey holds: form, topics and message counts, time spans, frames, mounting,
    points."""
    try:
        from treeloc.io.convert import survey_description

        d = survey_description(
            survey_source(survey, trajectory, sensor_side, scan_topic, odom_topic, extrinsic)
        )
    except TreelocError as exc:
        _fail(str(exc))
    if json_out:  # a survey that cannot be read is described too, and still fails (exit 2)
        _emit_json("info", d.facts, problem=None if d.problem is None else str(d.problem))
    else:
        typer.echo("\n".join(d.lines))
    if d.problem is not None:
        _fail(str(d.problem))


@_command(
    app,
    "calibrate",
    "treeloc calibrate map.gpkg day2/ day3/",
    "treeloc calibrate map.gpkg run2.bag run3.bag --scan-topic /scan -v",
)
def calibrate_cmd(
    map_path: Annotated[
        Path,
        typer.Argument(
            metavar="MAP.gpkg",
            help="The map whose match likelihood is calibrated (updated in place, atomically).",
        ),
    ],
    surveys: Annotated[
        list[Path],
        typer.Argument(
            help="Repeat surveys of mapped rows (any survey form; the options below apply to each)."
        ),
    ],
    config: ConfigOpt = None,
    overrides: SetOpt = None,
    sensor_side: SideOpt = None,
    scan_topic: ScanTopicOpt = None,
    odom_topic: OdomTopicOpt = None,
    extrinsic: ExtrinsicOpt = None,
    quiet: QuietOpt = False,
    verbose: VerboseOpt = 0,
    debug: DebugOpt = False,
) -> None:
    """Calibrate the match likelihood L(d) from repeat surveys, without truth (long-sequence
    matches)."""
    try:
        from treeloc.app import run_calibrate

        sources = [
            survey_source(sv, None, sensor_side, scan_topic, odom_topic, extrinsic)
            for sv in surveys
        ]
        summary = run_calibrate(map_path, sources, config, _progress(), overrides)
    except TreelocError as exc:
        _fail(str(exc))
    if not _cli_log.state.quiet:
        typer.echo(summary)


config_app = typer.Typer(
    help="Pipeline settings: see the defaults or a map's stored config.", no_args_is_help=True
)
app.add_typer(config_app, name="config")


class ConfigFormat(str, Enum):
    yaml = "yaml"
    json = "json"


@_command(
    config_app,
    "show",
    "treeloc config show",
    "treeloc config show --format json > cfg.json        # edit it, then:",
    "treeloc map day1/ -o map.gpkg --config cfg.json",
    "treeloc config show -m map.gpkg --set segmentation.gap_min_m=0.8",
)
def config_show_cmd(
    map_path: Annotated[
        Path | None,
        typer.Option("--map", "-m", help="Show this map's stored config instead of the defaults."),
    ] = None,
    fmt: Annotated[
        ConfigFormat, typer.Option("--format", help="Output format.")
    ] = ConfigFormat.yaml,
    config: ConfigOpt = None,
    overrides: SetOpt = None,
    quiet: QuietOpt = False,
    verbose: VerboseOpt = 0,
    debug: DebugOpt = False,
) -> None:
    """Print the resolved settings (defaults, or a map's; then --config and --set applied)."""
    try:
        from treeloc.app import config_text

        typer.echo(config_text(map_path, fmt.value, config, overrides))
    except TreelocError as exc:
        _fail(str(exc))


class BatchCmd(str, Enum):
    map = "map"
    localise = "localise"
    update = "update"


@_command(
    app,
    "batch",
    "treeloc batch map day1/ day2/ -o maps/",
    "treeloc batch localise day2/* -m map.gpkg -o matches/ --workers 2",
    "treeloc batch update d2/ d3/ -m map.gpkg -o out/ --scheduler tcp://host:8786",
    "treeloc batch localise day2/* -m map.gpkg -o matches/ --json",
)
def batch_cmd(
    command: Annotated[
        BatchCmd, typer.Argument(help="What to run on every survey: map, localise or update.")
    ],
    surveys: Annotated[
        list[Path], typer.Argument(help="Survey folders (or files), one task each.")
    ],
    output: Annotated[
        Path,
        typer.Option(
            "-o",
            "--output",
            help="Folder for one output per survey and summary.csv (created if its parent exists).",
        ),
    ],
    map_path: Annotated[
        Path | None, typer.Option("-m", "--map", help="The map (localise, update).")
    ] = None,
    scheduler: Annotated[
        str | None,
        typer.Option(
            "--scheduler",
            help="An existing Dask scheduler, e.g. tcp://host:8786 (default: a local cluster).",
        ),
    ] = None,
    workers: Annotated[
        int, typer.Option("--workers", min=1, help="Worker processes of the local cluster.")
    ] = 2,
    mode: Annotated[
        Mode, typer.Option("--mode", help="localise: online or offline.")
    ] = Mode.OFFLINE,
    direction: Annotated[
        Direction, typer.Option("--direction", help="localise: known or unknown.")
    ] = Direction.KNOWN,
    config: ConfigOpt = None,
    overrides: SetOpt = None,
    overwrite: Annotated[
        bool, typer.Option("--overwrite", help="Replace existing outputs.")
    ] = False,
    sensor_side: SideOpt = None,
    scan_topic: ScanTopicOpt = None,
    odom_topic: OdomTopicOpt = None,
    extrinsic: ExtrinsicOpt = None,
    quiet: QuietOpt = False,
    json_out: JsonOpt = False,
    verbose: VerboseOpt = 0,
    debug: DebugOpt = False,
) -> None:
    """Run map, localise or update on many surveys on a Dask cluster; one bad survey fails alone.

    The survey options (--sensor-side, --scan-topic, --odom-topic, --extrinsic) apply to every
    survey, as for one survey's command.

    Exit status 0 if every survey is ok, 1 if any failed, 2 if nothing ran.
    """
    try:
        from treeloc.batch import BatchCommand, run_batch

        # every survey read as one survey's command reads it (a picklable dict for the workers)
        one = survey_source(Path("."), None, sensor_side, scan_topic, odom_topic, extrinsic)
        source = {k: getattr(one, k) for k in SURVEY_OPTIONS}
        result = run_batch(
            BatchCommand(command.value),
            surveys,
            output,
            map_path,
            scheduler,
            workers,
            overwrite,
            {
                "mode": mode,
                "direction": direction,
                "config": config,
                "overrides": overrides,
                "source": source,
            },
            _progress(),
            _update_hook(source),
        )
    except TreelocError as exc:
        _fail(str(exc))
    if json_out:
        _emit_json("batch", result)
    elif not _cli_log.state.quiet:
        typer.echo(str(result), err=any(o.status != "ok" for o in result.outcomes))
    raise typer.Exit(result.exit_code)


def _update_hook(source: dict[str, Any]) -> Callable[[Path, Path, Path], int] | None:
    """``batch update``'s per-survey step, where the inventory provides one; ``source``: the
    survey options (:data:`SURVEY_OPTIONS`) every survey is read with."""
    import treeloc.app as app_mod
    from treeloc.io.survey import SurveySource

    run_update = getattr(app_mod, "run_update", None)
    if run_update is None:
        return None

    def apply(map_path: Path, survey: Path, changes: Path) -> int:
        src = SurveySource(Path(survey), **source)
        return int(run_update(map_path, src, changes=changes).n_trees)

    return apply


@_command(
    app,
    "report",
    "treeloc report map.gpkg -o report.html",
    "treeloc report map.gpkg --matches m.csv --survey day1/ -o report.html",
)
def report_cmd(
    map_path: Annotated[Path, typer.Argument(metavar="MAP.gpkg", help="The map to report on.")],
    output: Annotated[
        Path, typer.Option("-o", "--output", help="REPORT.html to write (one self-contained file).")
    ],
    matches: Annotated[
        Path | None, typer.Option("--matches", help="MATCHES.csv of a localised survey, to show.")
    ] = None,
    survey: Annotated[
        Path | None, typer.Option("--survey", help="The map's survey: adds each pass's side view.")
    ] = None,
    overwrite: Annotated[
        bool, typer.Option("--overwrite", help="Replace an existing report.")
    ] = False,
    trajectory: TrajOpt = None,
    sensor_side: SideOpt = None,
    scan_topic: ScanTopicOpt = None,
    odom_topic: OdomTopicOpt = None,
    extrinsic: ExtrinsicOpt = None,
    quiet: QuietOpt = False,
    verbose: VerboseOpt = 0,
    debug: DebugOpt = False,
) -> None:
    """Write one self-contained HTML page: plan view, each pass's profile and segmentation,
    matches. The survey options (-t, --sensor-side, ...) say how to read --survey."""
    try:
        from treeloc.app import run_report

        src = None
        if survey is not None:
            src = survey_source(survey, trajectory, sensor_side, scan_topic, odom_topic, extrinsic)
        summary = run_report(map_path, output, matches, src, overwrite, _progress())
    except TreelocError as exc:
        _fail(str(exc))
    if not _cli_log.state.quiet:
        typer.echo(summary)


plot_app = typer.Typer(
    help="Figures of your own data: a row's segmentation, its points, matches.",
    no_args_is_help=True,
)
app.add_typer(plot_app, name="plot")
RowOpt = Annotated[
    int | None, typer.Option("--row", help="The row pass (row_id, see `treeloc export --rows`).")
]
PlotOut = Annotated[Path, typer.Option("-o", "--output", help="Figure to write (.png or .svg).")]


def _plot(
    what: str,
    source: Path | SurveySource,
    output: Path,
    row: int | None,
    map_path: Path | None,
    trajectory: Path | None = None,
) -> None:
    try:
        from treeloc.app import run_plot

        typer.echo(run_plot(what, source, output, row, map_path, trajectory=trajectory))
    except TreelocError as exc:
        _fail(str(exc))


@_command(
    plot_app,
    "row",
    "treeloc plot row map.gpkg --row 3 -o row3.png",
    "treeloc plot row map.gpkg --row 0 -o row0.svg",
)
def plot_row_cmd(
    map_path: Annotated[Path, typer.Argument(metavar="MAP.gpkg")],
    output: PlotOut,
    row: RowOpt = None,
    quiet: QuietOpt = False,
    verbose: VerboseOpt = 0,
    debug: DebugOpt = False,
) -> None:
    """A row pass's height and volume profile with its segmentation (as Fig. 4)."""
    _plot("row", map_path, output, row, None)


@_command(
    plot_app,
    "points",
    "treeloc plot points day1/ --row 3 -o side3.png",
    "treeloc plot points day2/ --row 1 -m map.gpkg -o side1.png",
)
def plot_points_cmd(
    survey: SurveyArg,
    output: PlotOut,
    row: RowOpt = None,
    trajectory: TrajOpt = None,
    map_path: Annotated[
        Path | None, typer.Option("-m", "--map", help="Segment as this map was (its config).")
    ] = None,
    sensor_side: SideOpt = None,
    scan_topic: ScanTopicOpt = None,
    odom_topic: OdomTopicOpt = None,
    extrinsic: ExtrinsicOpt = None,
    quiet: QuietOpt = False,
    verbose: VerboseOpt = 0,
    debug: DebugOpt = False,
) -> None:
    """A row pass's points coloured by segment (as Fig. 5)."""
    try:
        src = survey_source(survey, trajectory, sensor_side, scan_topic, odom_topic, extrinsic)
    except TreelocError as exc:
        _fail(str(exc))
    _plot("points", src, output, row, map_path)


@_command(
    plot_app,
    "matches",
    "treeloc plot matches matches.csv -m map.gpkg -o matches.png",
)
def plot_matches_cmd(
    matches: Annotated[Path, typer.Argument(metavar="MATCHES.csv")],
    output: PlotOut,
    map_path: Annotated[
        Path | None, typer.Option("-m", "--map", help="The map the matches refer to.")
    ] = None,
    quiet: QuietOpt = False,
    verbose: VerboseOpt = 0,
    debug: DebugOpt = False,
) -> None:
    """Matched map tree and probability along the query."""
    _plot("matches", matches, output, None, map_path)


@_command(
    app,
    "experiment",
    "treeloc experiment table1 --small -o out/",
    "treeloc experiment all --seeds 3 -o experiments-out/",
)
def experiment_cmd(
    name: Annotated[
        str,
        typer.Argument(
            help="table1, fig4, fig5, table2, fig11, fig12, reverse, calibration, localisation, "
            "poses, turns, inventory, or all."
        ),
    ],
    output: Annotated[
        Path, typer.Option("-o", "--output", help="Folder for plots and CSVs.")
    ] = Path("experiments-out"),
    seeds: Annotated[int, typer.Option("--seeds", min=1, help="Orchard seeds to run over.")] = 3,
    small: Annotated[
        bool,
        typer.Option("--small", help="Tiny orchards (a quick check, not the paper's numbers)."),
    ] = False,
    trees: Annotated[
        str,
        typer.Option(
            "--trees",
            metavar="simple|individual",
            help="The simulator's trees (table2, fig11, fig12, reverse, calibration, "
            "localisation): simple (the README's numbers) or individual.",
        ),
    ] = "simple",
    quiet: QuietOpt = False,
    verbose: VerboseOpt = 0,
    debug: DebugOpt = False,
) -> None:
    """Reproduce the paper's tables and figures on simulated surveys; prints ours beside the
    paper's."""
    try:
        from treeloc.experiments import run_experiment

        run_experiment(
            name, output, seeds=seeds, small=small, quiet=_cli_log.state.quiet, trees=trees
        )
    except TreelocError as exc:
        _fail(str(exc))


@_command(
    app,
    "demo",
    "treeloc demo",
    "treeloc demo -o demo/ --orchard-seed 2 --full -v",
)
def demo_cmd(
    output: Annotated[
        Path,
        typer.Option(
            "-o", "--output", help="Folder for the simulated surveys, the map and the matches."
        ),
    ] = Path("treeloc-demo"),
    orchard_seed: Annotated[
        int, typer.Option("--orchard-seed", help="Which simulated orchard.")
    ] = 0,
    full: Annotated[
        bool,
        typer.Option(
            "--full", help="A full-size orchard (about a minute) instead of the tiny one."
        ),
    ] = False,
    quiet: QuietOpt = False,
    verbose: VerboseOpt = 0,
    debug: DebugOpt = False,
) -> None:
    """The main job on a built-in example: simulate an orchard and a repeat scan, map, localise,
    score."""
    try:
        from treeloc.experiments.demo import run_demo

        typer.echo(run_demo(output, orchard_seed=orchard_seed, small=not full))
    except TreelocError as exc:
        _fail(str(exc))


from treeloc.simulate.cli import simulate_cmd  # noqa: E402  (light: typer and enums only)

_command(
    app,
    "simulate",
    "treeloc simulate day1/ --scenario map --small",
    "treeloc simulate day2/ --scenario repeat --seed 1 --small",
    "treeloc simulate run/ --scenario repeat --format rosbag2",
)(simulate_cmd)


class Shell(str, Enum):
    bash = "bash"
    zsh = "zsh"
    fish = "fish"


#: the environment variable that asks ``treeloc`` for completions (click's convention)
COMPLETE_VAR = "_TREELOC_COMPLETE"


@_command(
    app,
    "completion",
    'eval "$(treeloc completion bash)"          # in ~/.bashrc',
    "treeloc completion zsh > ~/.zfunc/_treeloc   # fpath+=~/.zfunc; compinit",
    "treeloc completion fish > ~/.config/fish/completions/treeloc.fish",
)
def completion_cmd(
    shell: Annotated[Shell, typer.Argument(help="The shell to print the script for.")] = Shell.bash,
) -> None:
    """Print the tab-completion script of a shell: commands, options and their choices."""
    from typer._completion_classes import completion_init
    from typer._completion_shared import get_completion_script

    completion_init()
    script = get_completion_script(prog_name="treeloc", complete_var=COMPLETE_VAR, shell=shell)
    typer.echo(script)


#: the commands' garbage-collection thresholds (Python's default: 700, 10, 10)
GC_THRESHOLDS = (50_000, 20, 20)


def main(argv: list[str] | None = None) -> int:
    """Console entry point: run a command; return its exit status.

    Every failure is one line on stderr: bad input and usage errors exit 2, Ctrl-C 130
    (SIGTERM 143), anything unexpected 1 (``--debug`` or ``TREELOC_DEBUG=1`` re-raises it with
    its traceback).
    """
    from treeloc import _cli_errors as ce

    # A command imports ~10^5 long-lived objects (numba, scipy, pydantic) and makes little
    # cyclic garbage: with the default thresholds the collector traverses them again and again
    # (~0.1 s of a `treeloc map`). Collections are made rarer, not stopped.
    gc.set_threshold(*GC_THRESHOLDS)
    args = sys.argv[1:] if argv is None else list(argv)
    if COMPLETE_VAR in os.environ:  # the shell asks for completions (`treeloc completion`)
        from typer._completion_classes import completion_init

        completion_init()
    with ce.guard(args) as status:
        status.code = app(args=args, prog_name="treeloc", standalone_mode=False) or 0
    if argv is None:
        # The console command ends here: the interpreter's exit collects garbage several times
        # over every live object (~0.13 s). Frozen, they are left to the exit to free.
        gc.freeze()
    return status.code
