"""What the commands do, with files: check outputs, load, call the core, write.

The CLI only parses and prints; the core (:mod:`treeloc.pipeline`, :mod:`treeloc.localise`,
:mod:`treeloc.calibration`) knows no files. Every function here returns a result object the
CLI formats.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import math
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import TYPE_CHECKING, Any

from treeloc.config import (
    Direction,
    DirectionModel,
    Mode,
    MotionModel,
    Transitions,
    TreelocConfig,
    load_config,
)
from treeloc.errors import InputError
from treeloc.io.atomic import (
    atomic_paths,
    check_not_input,
    check_output,
    run_json_path,
    with_run_json,
    write_all,
)

#: a ``progress(iterable, label, total)`` wrapper (a progress bar), or None
Progress = Any

log = logging.getLogger(__name__)


def _plain(value: Any) -> Any:
    """A summary's value as JSON: paths and enums as strings, NaN as null, tuples as lists."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return summary_dict(value)
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, Enum):
        return _plain(value.value)
    if isinstance(value, Path):
        return str(value)
    if hasattr(value, "item") and not isinstance(value, str):  # a numpy scalar
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def summary_dict(summary: Any) -> dict[str, Any]:
    """A command's summary (a result dataclass, or a dict) as a JSON-ready dict: its fields,
    plus the properties it lists in ``JSON_EXTRA``. The keys are documented in docs/formats.md
    ("--json summaries") and only ever grow."""
    if dataclasses.is_dataclass(summary) and not isinstance(summary, type):
        d = {f.name: getattr(summary, f.name) for f in dataclasses.fields(summary)}
        d.update({k: getattr(summary, k) for k in getattr(summary, "JSON_EXTRA", ())})
    else:
        d = dict(summary)
    out: dict[str, Any] = _plain(d)
    return out


def _log_survey(s: Any, seconds: float, n_points: int | None = None) -> None:
    """INFO: what was read (``n_points``: of a survey streamed, not held); DEBUG: where from
    and where it sits."""
    log.info(
        "read %s points and %s poses in %.1f s",
        f"{len(s) if n_points is None else n_points:,}",
        f"{len(s.trajectory):,}",
        seconds,
    )
    log.debug(
        "survey origin %s, sensor side %s, inputs %s",
        s.origin.tolist(),
        "right" if s.sensor_side > 0 else "left",
        ", ".join(str(x.get("path", x)) if isinstance(x, dict) else str(x) for x in s.sources),
    )


def check_crs(crs: str | None) -> str | None:
    """The CRS as given, after checking that pyproj knows it (before any work)."""
    if crs is None:
        return None
    import pyproj

    try:
        pyproj.CRS.from_user_input(crs)
    except pyproj.exceptions.CRSError:
        raise InputError("--crs", f"{crs!r} is not a known CRS (e.g. EPSG:32754)") from None
    return crs


@dataclass(frozen=True)
class MapSummary:
    """What ``treeloc map`` did."""

    output: Path
    n_trees: int
    n_small: int
    n_passes: int
    n_points: int
    seconds: float
    read_seconds: float

    def __str__(self) -> str:
        return (
            f"{self.output}: {self.n_trees} trees ({self.n_small} small) in {self.n_passes} row "
            f"passes from {self.n_points:,} points; {self.seconds:.1f} s (read "
            f"{self.read_seconds:.1f} s)"
        )


if TYPE_CHECKING:
    from treeloc.io.survey import SurveySource


def _not_an_input(
    outputs: Sequence[str | Path], survey: Any, trajectory: Path | None, *more: Path
) -> None:
    """No output is a file of the survey (or the map) the command reads."""
    from treeloc.io.survey import survey_files

    check_not_input(outputs, [*survey_files(survey, trajectory), *more])


def _survey_path(survey: Path | SurveySource) -> Path:
    """The path a survey argument names (a bare path, or a :class:`SurveySource`'s)."""
    return Path(survey) if isinstance(survey, (str, Path)) else Path(survey.path)


def run_map(
    survey: Path | SurveySource,
    output: Path,
    trajectory: Path | None = None,
    config: Path | None = None,
    crs: str | None = None,
    sensor_side: int | None = None,
    overwrite: bool = False,
    progress: Progress = None,
    overrides: list[str] | None = None,
) -> MapSummary:
    """``treeloc map``: survey -> GeoPackage map."""
    from treeloc.io.stream import open_stream

    check_output(output, overwrite)  # fail before the long work, not after it
    _not_an_input([output], survey, trajectory)
    crs = check_crs(crs)
    cfg = load_config(config, overrides)
    t0 = time.perf_counter()
    log.info("reading survey %s", getattr(survey, "path", survey))
    # Opened first: a LAZ file's points are decoded by a child process from here on (unless
    # `treeloc map` started it already), while the trajectory is read and the pipeline's
    # modules are imported.
    stream = open_stream(survey, trajectory, sensor_side)
    from treeloc.io.mapfile import write_map
    from treeloc.io.provenance import checksums_in_background, run_record
    from treeloc.io.validate import no_trees_error
    from treeloc.pipeline import map_survey_stream
    from treeloc.treemap import TreeMap

    # Streamed: each row pass is mapped once its points are read (memory bounded by a pass).
    # Once the points are read, the inputs' checksums and the writer's modules are done
    # alongside the last passes, on the cores the decoding leaves.
    ahead: list[threading.Thread] = []

    def after_reading() -> None:
        if not ahead:
            ahead.append(checksums_in_background(stream.sources))
            ahead.append(_import_in_background("pyogrio.raw", "shapely"))

    result = map_survey_stream(stream, cfg, progress, after_reading)
    for thread in ahead:
        thread.join()
    s = result.survey
    t_read = result.timings["read"]
    _log_survey(s, t_read, result.n_points)
    if len(result.trees) == 0:
        raise no_trees_error(s, result, cfg, "map")  # an empty map is never a success
    provenance = run_record(
        "map",
        inputs=s.sources,
        origin=s.origin.tolist(),
        sensor_side=s.sensor_side,
        likelihood_source="default",
    )
    provenance.pop("command")
    survey_row = _survey_info(provenance["inputs"])
    tree_map = TreeMap.from_survey_trees(result, provenance, crs=crs, survey=survey_row)
    log.info("writing %s: %d trees, %d plants", output, tree_map.n_trees, tree_map.n_plants)
    write_map(output, tree_map, overwrite=overwrite)
    return MapSummary(
        output,
        len(result.trees),
        int(result.trees.small.sum()),
        len(result.passes),
        result.n_points,
        time.perf_counter() - t0,
        t_read,
    )


def _import_in_background(*modules: str) -> threading.Thread:
    """Import ``modules`` in a thread (errors are left to the import that needs them), without
    the pyproj that a map does not need (:mod:`treeloc._imports`)."""

    from treeloc._imports import import_without_pyproj

    def work() -> None:
        for name in modules:
            with contextlib.suppress(ImportError):
                import_without_pyproj(name)

    thread = threading.Thread(target=work, name="treeloc-imports", daemon=True)
    thread.start()
    return thread


def _utc_now() -> str:
    """Now, as the GeoPackage DATETIME ``YYYY-MM-DDTHH:MM:SS.sssZ``."""
    t = time.time()
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(t)) + f".{int(t % 1 * 1000):03d}Z"


def _survey_info(inputs: list[dict[str, Any]]) -> dict[str, Any]:
    """A survey's identity for the map's surveys table: when, the checksums of its files."""
    from treeloc.io.mapfile import survey_fingerprint

    return {
        "recorded_utc": _utc_now(),
        "fingerprint": survey_fingerprint(inputs),
        "inputs": json.dumps(inputs),
    }


def query_config(tree_map: Any, config: Path | None, overrides: list[str] | None) -> TreelocConfig:
    """The config a query is segmented and matched with: the map's, unless told otherwise.

    ``--config`` and ``--set`` apply on top of the map's stored config.
    """
    if config is None and not overrides:
        return tree_map.config
    return load_config(config, overrides, base=tree_map.config.model_dump(mode="json"))


@dataclass(frozen=True)
class LocaliseSummary:
    """What ``treeloc localise`` did."""

    output: Path
    n_trees: int
    n_passes: int
    n_map_trees: int
    mode: Mode
    direction: Direction
    n_confident: int
    seconds: float
    poses: Path | None = None
    n_poses: int = 0
    median_std_m: float = float("nan")

    def __str__(self) -> str:
        text = (
            f"{self.output}: {self.n_trees} trees in {self.n_passes} passes matched to "
            f"{self.n_map_trees} map trees ({self.mode.value}, direction {self.direction.value}); "
            f"{self.n_confident} with probability > 0.9; {self.seconds:.1f} s"
        )
        if self.poses is not None:
            text += (
                f"\n{self.poses}: {self.n_poses} poses in the map's frame "
                f"(median std_m {self.median_std_m:.2f} m)"
            )
        return text


def run_localise(
    survey: Path | SurveySource,
    map_path: Path,
    output: Path,
    trajectory: Path | None = None,
    mode: Mode = Mode.OFFLINE,
    direction: Direction = Direction.KNOWN,
    start_row: int | None = None,
    config: Path | None = None,
    sensor_side: int | None = None,
    overwrite: bool = False,
    progress: Progress = None,
    model: MotionModel = MotionModel.MIRRORED,
    overrides: list[str] | None = None,
    poses: Path | None = None,
    transitions: Transitions | None = None,
) -> LocaliseSummary:
    """``treeloc localise``: segment the query survey, match its trees to the map, write
    MATCHES.csv.

    With ``poses``, also the vehicle's poses in the map's frame (POSES.csv, :mod:`treeloc.pose`),
    written together with MATCHES.csv: all outputs or none.
    """
    import numpy as np

    from treeloc.io.export import MATCHES_COLUMNS, csv_text
    from treeloc.io.mapfile import read_map
    from treeloc.io.provenance import run_record
    from treeloc.io.survey import load_survey
    from treeloc.io.validate import no_trees_error
    from treeloc.localise import localise_trees
    from treeloc.pipeline import map_survey

    mode, direction, model = Mode(mode), Direction(direction), MotionModel(model)
    outputs = with_run_json(output, overwrite)  # checked; `-o -` (stdout): no run.json
    if poses is not None:
        pose_outputs = with_run_json(poses, overwrite)
        if {Path(o).resolve() for o in pose_outputs} & {Path(o).resolve() for o in outputs}:
            raise InputError(poses, "--poses must differ from -o")
        outputs = outputs + pose_outputs
    _not_an_input(outputs, survey, trajectory, map_path)
    t0 = time.perf_counter()
    log.info("reading the map %s", map_path)
    tree_map = read_map(map_path)
    if tree_map.n_trees == 0:
        raise InputError(map_path, "the map holds no trees")
    log.debug("map: %d trees, %d plants", tree_map.n_trees, tree_map.n_plants)
    cfg = query_config(tree_map, config, overrides)
    if start_row is not None:
        from treeloc.localise import _start_row_prior

        _start_row_prior(tree_map, start_row)  # an unknown row fails before the survey is read
    log.info("reading survey %s", getattr(survey, "path", survey))
    t_read = time.perf_counter()
    s = load_survey(survey, trajectory, sensor_side=sensor_side)
    _log_survey(s, time.perf_counter() - t_read)
    result = map_survey(s, cfg, progress)
    if transitions is not None:  # --transitions wins over the config
        loc_cfg = cfg.localisation.model_copy(update={"transitions": Transitions(transitions)})
        cfg = cfg.model_copy(update={"localisation": loc_cfg})
    if len(result.trees) == 0:
        raise no_trees_error(s, result, cfg, "localisation")
    log.info(
        "localising %d trees against %d map trees (%s, direction %s, model %s, transitions %s)",
        len(result.trees),
        tree_map.n_trees,
        mode.value,
        direction.value,
        model.value,
        cfg.localisation.transitions.value,
    )
    matches = localise_trees(tree_map, result, mode, direction, model, start_row, cfg.localisation)
    log.debug(
        "matches: median probability %.3f, %d of %d above 0.9",
        float(np.median(matches.probability)),
        int((matches.probability > 0.9).sum()),
        len(matches.probability),
    )
    t = result.trees
    mt = tree_map.trees
    columns = {
        "obs_id": np.arange(len(t)),
        "pass_id": t.row_id,
        "time": t.time,
        "x": t.x + s.origin[0],
        "y": t.y + s.origin[1],
        "width": t.width,
        "tree_id": mt.tree_id[matches.tree],
        "plant_id": mt.plant_id[matches.tree],
        "probability": matches.probability,
        "map_row_id": mt.row_id[matches.tree],
        "map_index": mt.index[matches.tree],
    }
    record = run_record(
        "localise",
        config=cfg.model_dump(mode="json"),
        inputs=[*s.sources, map_path],
        mode=mode.value,
        direction=direction.value,
        model=model.value,
        transitions=cfg.localisation.transitions.value,
        start_row=start_row,
    )
    estimate = None
    contents = [csv_text(MATCHES_COLUMNS, columns), json.dumps(record, indent=1)]
    contents = contents[: 2 if run_json_path(output) in outputs else 1]
    if poses is not None:
        from treeloc.pose import POSES_COLUMNS, platform_poses

        log.info("estimating the vehicle's poses in the map's frame")
        estimate = platform_poses(tree_map, result, matches, cfg.pose)
        contents.append(csv_text(POSES_COLUMNS, estimate.poses.columns()))
        if run_json_path(poses) in outputs:
            contents.append(json.dumps({**record, "matches": str(output)}, indent=1))
    log.info("writing %s", ", ".join(str(o) for o in outputs) or "stdout")
    write_all(list(zip(outputs, contents, strict=True)), overwrite)
    n_poses = 0 if estimate is None else len(estimate.poses)
    std = float(np.median(estimate.poses.std_m)) if estimate is not None and n_poses else np.nan
    return LocaliseSummary(
        output,
        len(t),
        len(result.passes),
        tree_map.n_trees,
        mode,
        direction,
        int((matches.probability > 0.9).sum()),
        time.perf_counter() - t0,
        poses,
        n_poses,
        std,
    )


def run_calibrate(
    map_path: Path,
    surveys: list[Path] | list[SurveySource],
    config: Path | None = None,
    progress: Progress = None,
    overrides: list[str] | None = None,
) -> str:
    """``treeloc calibrate``: self-calibrate the map's match likelihood from repeat surveys.

    The repeat surveys are segmented with the map's stored config (``--config``/``--set`` on
    top of it), as ``localise`` does.
    """
    import numpy as np

    from treeloc.calibration import SelfCalibrationMethod, self_calibrate
    from treeloc.io.mapfile import read_map, update_likelihood
    from treeloc.io.provenance import file_checksum
    from treeloc.io.survey import load_survey
    from treeloc.likelihood import calibrate
    from treeloc.pipeline import map_survey

    check_output(map_path, overwrite=True)  # replaced in place: a writable regular file
    tree_map = read_map(map_path)
    cfg = query_config(tree_map, config, overrides)
    sigs, row_starts = tree_map.height_signature, tree_map.row_starts
    same = []
    methods: set[str] = set()
    for sv in surveys:
        log.info("reading survey %s", getattr(sv, "path", sv))
        result = map_survey(load_survey(sv), cfg, progress)
        obs = result.trees.height_signature
        try:
            sc = self_calibrate(
                obs, sigs, row_starts, cfg=cfg.calibration, settings=cfg.self_calibration
            )
            methods.add(f"sequence matching, length {cfg.self_calibration.sequence_length}")
        except ValueError:
            # Rows too short for unambiguous sequences: confident smoother matches.
            try:
                sc = self_calibrate(
                    obs,
                    sigs,
                    row_starts,
                    method=SelfCalibrationMethod.HMM_SMOOTHER,
                    localiser_cfg=cfg.localisation.model_copy(
                        update={"direction": DirectionModel.MIRRORED}
                    ),
                    cfg=cfg.calibration,
                    settings=cfg.self_calibration,
                )
                methods.add(f"HMM smoother, p >= {cfg.self_calibration.smoother_min_probability}")
            except ValueError as exc:
                raise InputError(_survey_path(sv), f"cannot self-calibrate ({exc})") from None
        same.append(sc.same_diffs)
    lik = calibrate(np.concatenate(same), cfg=cfg.calibration)
    pairs = sum(int(x.size) for x in same)
    update_likelihood(
        map_path,
        lik.to_table(),
        {
            "likelihood_source": f"self-calibrated ({'; '.join(sorted(methods))})",
            "calibration_inputs": [
                {"path": str(p), "sha256": file_checksum(p) if p.is_file() else None}
                for p in (_survey_path(sv) for sv in surveys)
            ],
        },
    )
    return (
        f"{map_path}: match likelihood self-calibrated from {pairs} confident correspondences "
        f"in {len(surveys)} survey(s)"
    )


def config_text(
    map_path: Path | None = None,
    fmt: str = "yaml",
    config: Path | None = None,
    overrides: list[str] | None = None,
) -> str:
    """``treeloc config show``: the defaults, or a map's stored config, as YAML or JSON."""
    if map_path is not None:
        from treeloc.io.mapfile import read_map

        base = read_map(map_path).config.model_dump(mode="json")
        cfg = load_config(config, overrides, base=base)
    else:
        cfg = load_config(config, overrides)
    data = cfg.model_dump(mode="json")
    if fmt == "json":
        return json.dumps(data, indent=2)
    import yaml

    return str(yaml.safe_dump(data, sort_keys=False, default_flow_style=False))


@dataclass(frozen=True)
class UpdateSummary:
    """What ``treeloc update`` did."""

    map_path: Path
    survey_id: int
    n_observed: int
    n_recorded: int
    n_missing: int
    n_new: int
    n_localised_passes: int
    n_passes: int
    forced: bool
    seconds: float

    @property
    def n_trees(self) -> int:
        """Trees the survey observed (``batch update``'s count)."""
        return self.n_observed

    def __str__(self) -> str:
        again = " (recorded again, --force)" if self.forced else ""
        return (
            f"{self.map_path}: survey {self.survey_id}{again}: {self.n_observed} trees observed in "
            f"{self.n_passes} passes ({self.n_localised_passes} tied to the map), "
            f"{self.n_recorded} "
            f"recorded in the history; {self.n_missing} plants missing, {self.n_new} new; "
            f"{self.seconds:.1f} s"
        )


def run_update(
    map_path: Path,
    survey: Any,
    changes: Path | None = None,
    trajectory: Path | None = None,
    force: bool = False,
    config: Path | None = None,
    sensor_side: int | None = None,
    overwrite: bool = False,
    progress: Progress = None,
    overrides: list[str] | None = None,
) -> UpdateSummary:
    """``treeloc update``: localise a survey against the map (offline, mirrored model, gear
    known), record its observations in the map's history and the changes it saw; the map is
    replaced atomically (copy, change, rename), CHANGES.csv (and its run.json) written with it.
    """
    import numpy as np

    from treeloc.inventory import CHANGE_COLUMNS, update_inventory
    from treeloc.io.export import write_csv
    from treeloc.io.mapfile import apply_update, read_map
    from treeloc.io.provenance import run_record
    from treeloc.io.survey import load_survey
    from treeloc.localise import localise_trees
    from treeloc.pipeline import map_survey

    to_stdout = changes is not None and str(changes) == "-"
    outputs = [] if changes is None or to_stdout else [changes, run_json_path(changes)]
    for o in outputs:
        check_output(o, overwrite)
    _not_an_input(outputs, survey, trajectory, map_path)
    t0 = time.perf_counter()
    log.info("reading the map %s", map_path)
    tree_map = read_map(map_path, history=False)
    if tree_map.n_trees == 0:
        raise InputError(map_path, "the map holds no trees")
    cfg = query_config(tree_map, config, overrides)
    log.info("reading survey %s", getattr(survey, "path", survey))
    t_read = time.perf_counter()
    s = load_survey(survey, trajectory, sensor_side=sensor_side)
    _log_survey(s, time.perf_counter() - t_read)
    record = run_record(
        "update", config=cfg.model_dump(mode="json"), inputs=[*s.sources, map_path], force=force
    )
    info = _survey_info(run_record("update", inputs=s.sources)["inputs"])
    known = tree_map.surveys.fingerprint
    again = np.flatnonzero((known == info["fingerprint"]) & (known != ""))
    if again.size and not force:
        sid = int(tree_map.surveys.survey_id[again[0]])
        raise InputError(
            _survey_path(survey),
            f"already recorded in {map_path} as survey {sid} (same file checksums); --force "
            "records it again",
        )
    result = map_survey(s, cfg, progress)
    log.info("localising %d trees against %d map trees", len(result.trees), tree_map.n_trees)
    matches = localise_trees(
        tree_map,
        result,
        Mode.OFFLINE,
        Direction.KNOWN,
        MotionModel.MIRRORED,
        None,
        cfg.localisation,
    )
    survey_id = int(tree_map.surveys.survey_id.max(initial=-1)) + 1
    upd = update_inventory(tree_map, result, matches, survey_id, cfg.inventory)
    log.info(
        "survey %d: %d observations recorded, %d plants missing, %d new; writing %s",
        survey_id,
        len(upd.history),
        upd.n_missing,
        upd.n_new,
        map_path,
    )
    row = {
        **info,
        "survey_id": survey_id,
        "kind": "update",
        "n_observed": upd.n_observed,
        "n_recorded": len(upd.history),
        "n_new": upd.n_new,
        "n_missing": upd.n_missing,
        "forced": bool(again.size),
        "time_start": upd.time_start,
        "time_end": upd.time_end,
    }
    record["survey_id"] = survey_id
    c = upd.changes
    if not outputs:
        apply_update(map_path, upd, row)
        if to_stdout:  # the map first: CHANGES on stdout are of a recorded update
            write_csv("-", CHANGE_COLUMNS, {k: c.column(k) for k in CHANGE_COLUMNS})
    else:
        with atomic_paths(outputs, overwrite) as (tmp_csv, tmp_run):
            write_csv(
                tmp_csv, CHANGE_COLUMNS, {k: c.column(k) for k in CHANGE_COLUMNS}, overwrite=True
            )
            tmp_run.write_text(json.dumps(record, indent=1))
            apply_update(map_path, upd, row)
    return UpdateSummary(
        map_path,
        survey_id,
        upd.n_observed,
        len(upd.history),
        upd.n_missing,
        upd.n_new,
        upd.n_localised_passes,
        upd.n_passes,
        bool(again.size),
        time.perf_counter() - t0,
    )


@dataclass(frozen=True)
class HistorySummary:
    """What ``treeloc history`` wrote."""

    output: Path | None  # None: stdout
    n_observations: int
    n_plants: int
    n_surveys: int
    plant: int | None = None

    def __str__(self) -> str:
        what = f"plant {self.plant}" if self.plant is not None else f"{self.n_plants} plants"
        where = "stdout" if self.output is None else self.output
        return f"{where}: {self.n_observations} observations of {what} in {self.n_surveys} surveys"


def run_history(
    map_path: Path, output: Path, plant: int | None = None, overwrite: bool = False
) -> HistorySummary:
    """``treeloc history``: the map's history (or one plant's) as HISTORY.csv (``-``: stdout)."""
    from treeloc.io.export import HISTORY_COLUMNS, STDOUT, csv_text
    from treeloc.io.mapfile import read_history
    from treeloc.io.provenance import run_record, with_provenance

    to_stdout = str(output) == STDOUT
    with_run_json(output, overwrite)  # HISTORY.csv and its run.json, before reading the map
    log.info("reading the history of %s", map_path)
    h = read_history(map_path, plant)
    text = csv_text(HISTORY_COLUMNS, {c: h.column(c) for c in HISTORY_COLUMNS})
    record = run_record("history", inputs=[map_path], plant=plant)
    write_all(with_provenance([(output, text)], record, overwrite), overwrite)
    return HistorySummary(
        None if to_stdout else output,
        len(h),
        len(set(h.plant_id.tolist())),
        len(set(h.survey_id.tolist())),
        plant,
    )


def run_report(
    map_path: Path,
    output: Path,
    matches: Path | None = None,
    survey: Path | SurveySource | None = None,
    overwrite: bool = False,
    progress: Progress = None,
) -> str:
    """``treeloc report``: one self-contained HTML page of a map (and matches, survey)."""
    from treeloc.io.mapfile import read_map
    from treeloc.io.provenance import run_record, with_provenance
    from treeloc.report import build_report
    from treeloc.viz import read_matches

    with_run_json(output, overwrite)  # REPORT.html and its run.json, before any work
    tree_map = read_map(map_path)
    m = read_matches(matches) if matches is not None else None
    result = None
    if survey is not None:
        from treeloc.io.survey import load_survey
        from treeloc.pipeline import map_survey

        s = load_survey(survey)
        result = map_survey(s, tree_map.config, progress)
    from treeloc.io.mapfile import read_history

    h = read_history(map_path)
    history = {c: h.column(c) for c in ("plant_id", "survey_id", "height")}
    page = build_report(tree_map, m, result, history, title=f"treeloc report: {map_path.name}")
    inputs: list[str | Path] = [map_path, *([matches] if matches is not None else [])]
    if result is not None:
        inputs.extend(result.survey.sources)
    record = run_record("report", inputs=inputs)
    write_all(with_provenance([(output, page)], record, overwrite), overwrite)
    return f"{output}: report of {map_path} ({len(page) / 1e6:.1f} MB)"


def run_plot(
    what: str,
    source: Path | SurveySource,
    output: Path,
    row: int | None = None,
    map_path: Path | None = None,
    overwrite: bool = True,
    trajectory: Path | None = None,
) -> str:
    """``treeloc plot row|points|matches``: one figure of a user's own data (PNG or SVG)."""
    from treeloc import viz
    from treeloc.io.mapfile import read_map

    check_output(output, overwrite)
    path = source if isinstance(source, Path) else source.path  # a survey's options: points
    if what == "row":
        tree_map = read_map(path)
        if row is None:
            raise InputError("--row", "give the row pass to plot (see `treeloc export --rows`)")
        fig = viz.row_figure(tree_map, row)
    elif what == "points":
        from treeloc.io.survey import load_survey
        from treeloc.pipeline import map_survey

        if row is None:
            raise InputError("--row", "give the row pass to plot")
        cfg = read_map(map_path).config if map_path is not None else None
        result = map_survey(load_survey(source, trajectory), cfg)
        passes = {p.row.row_id: p for p in result.passes}
        if row not in passes:
            raise InputError(
                "--row", f"the survey has no row pass {row} (passes: {', '.join(map(str, passes))})"
            )
        fig = viz.points_figure(passes[row])
    elif what == "matches":
        if map_path is None:
            raise InputError("-m", "plot matches needs the map: -m MAP.gpkg")
        fig = viz.matches_figure(read_map(map_path), viz.read_matches(path))
    else:
        raise InputError(what, "unknown plot (row, points, matches)")
    viz.save(fig, output)
    return f"{output}: {what} plot"
