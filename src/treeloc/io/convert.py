"""``treeloc convert`` and ``treeloc info``: any accepted survey -> the contract's folder form,
and a description of what a survey holds."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from treeloc.errors import InputError, OutputExistsError
from treeloc.io.atomic import atomic_paths
from treeloc.io.survey import (
    SurveyForm,
    SurveySource,
    load_bag_survey,
    load_source,
    resolve_survey,
    survey_form,
)
from treeloc.survey import Survey

POINTS_NAME, TRAJECTORY_NAME = "points.laz", "trajectory.csv"


def convert_survey(src: SurveySource, outdir: str | Path, overwrite: bool = False) -> str:
    """Write the survey ``src`` as ``OUTDIR/points.laz`` + ``OUTDIR/trajectory.csv``, both or none.

    ``outdir`` is created if its parent exists. Points keep full precision (LAS 1.4 format 6,
    1 mm, the origin as LAS offset) and time order; the trajectory is the contract's Euler CSV
    (for a bag: the body's poses, the odometry's child frame). Returns a one-line summary.
    """
    from treeloc.io.las import write_points
    from treeloc.io.trajectory import write_trajectory

    out = Path(outdir)
    if out.exists() and not out.is_dir():
        raise InputError(out, "output exists and is not a folder")
    if not out.parent.exists():
        raise InputError(out.parent, "output folder does not exist")
    targets = (out / POINTS_NAME, out / TRAJECTORY_NAME)
    for target in targets:
        if target.exists() and not overwrite:
            raise OutputExistsError(target)
    survey = load_source(src)
    created = not out.exists()
    out.mkdir(exist_ok=True)
    try:
        # both written to temporary names, renamed into place only when both are complete
        with atomic_paths(list(targets), overwrite) as (tmp_points, tmp_traj):
            write_points(tmp_points, survey.xyz, survey.gps_time, survey.origin)
            write_trajectory(tmp_traj, survey.trajectory, survey.origin)
    except BaseException:
        if created and not any(out.iterdir()):
            out.rmdir()
        raise
    note = (
        "" if survey.sensor_side > 0 else "; the scanner looks LEFT: use --sensor-side left with it"
    )
    return f"{out}: {len(survey):,} points, {len(survey.trajectory):,} poses{note}"


def _span(t: np.ndarray) -> str:
    return f"{t[0]:.3f} .. {t[-1]:.3f} s ({t[-1] - t[0]:.1f} s)" if t.size else "none"


def _survey_lines(s: Survey) -> list[str]:
    traj = s.trajectory
    rate = (len(traj) - 1) / (traj.time[-1] - traj.time[0]) if len(traj) > 1 else float("nan")
    lo, hi = s.xyz.min(axis=0) + s.origin, s.xyz.max(axis=0) + s.origin
    return [
        f"points: {len(s):,}, time {_span(s.gps_time)}",
        f"poses: {len(traj):,} at {rate:.1f} Hz, time {_span(traj.time)}",
        f"extent: x {lo[0]:.2f} .. {hi[0]:.2f}, y {lo[1]:.2f} .. {hi[1]:.2f}, z {lo[2]:.2f} .. "
        f"{hi[2]:.2f} m",
        f"sensor side: {'right' if s.sensor_side > 0 else 'left'}",
    ]


def _survey_facts(s: Survey) -> dict[str, Any]:
    """What a read survey holds, for ``treeloc info --json`` (keys: docs/formats.md)."""
    traj = s.trajectory
    rate = (len(traj) - 1) / (traj.time[-1] - traj.time[0]) if len(traj) > 1 else float("nan")
    lo, hi = s.xyz.min(axis=0) + s.origin, s.xyz.max(axis=0) + s.origin

    def span(t: np.ndarray) -> list[float] | None:
        return [float(t[0]), float(t[-1])] if t.size else None

    return {
        "n_points": len(s),
        "points_time_s": span(s.gps_time),
        "n_poses": len(traj),
        "pose_rate_hz": float(rate),
        "poses_time_s": span(traj.time),
        "extent_m": {a: [float(lo[i]), float(hi[i])] for i, a in enumerate("xyz")},
        "sensor_side": "right" if s.sensor_side > 0 else "left",
    }


@dataclass
class SurveyDescription:
    """What ``treeloc info`` says of a survey: ``lines`` for people, ``facts`` for programs
    (``--json``), and the problem that stops it being read, if any."""

    lines: list[str]
    facts: dict[str, Any] = field(default_factory=dict)
    problem: InputError | None = None


def survey_description(src: SurveySource) -> SurveyDescription:
    """Describe what ``src`` holds (form, topics, counts, spans, frames, mounting, points)."""
    form = survey_form(src.path, src.trajectory)
    d = SurveyDescription([f"survey: {src.path}"], {"survey": str(src.path), "form": form.value})
    try:
        if form in (SurveyForm.ROS1_BAG, SurveyForm.ROS2_BAG):
            survey, report = load_bag_survey(src)
            d.lines += report.lines()
            d.lines += _survey_lines(survey)[2:3]  # the extent; the rest is in the report
            if src.sensor_side is not None:
                d.lines.append(
                    f"sensor side: {'right' if src.sensor_side > 0 else 'left'} (--sensor-side)"
                )
            d.facts.update(_survey_facts(survey))
            d.facts["bag"] = {k: v for k, v in asdict(report).items() if k != "path"}
            return d
        from treeloc.io.trajectory import trajectory_form

        points, traj = resolve_survey(src.path, src.trajectory)
        d.lines += [
            f"form: {form.value}",
            f"points file: {points}",
            f"trajectory file: {traj} ({trajectory_form(traj)})",
        ]
        d.facts.update(
            points_file=str(points),
            trajectory_file=str(traj),
            trajectory_form=trajectory_form(traj),
        )
        survey = load_source(src)
        d.lines += _survey_lines(survey)
        d.facts.update(_survey_facts(survey))
        return d
    except InputError as exc:
        if form in (SurveyForm.ROS1_BAG, SurveyForm.ROS2_BAG):
            d.lines += _bag_topics(src)
        d.problem = exc
        return d


def describe_survey(src: SurveySource) -> tuple[list[str], InputError | None]:
    """Lines describing what ``src`` holds (form, topics, counts, spans, frames, mounting,
    points), and the problem that stops it being read, if any."""
    d = survey_description(src)
    return d.lines, d.problem


def _bag_topics(src: SurveySource) -> list[str]:
    """The topics of a bag that could not be read as a survey (best effort)."""
    from treeloc.io.bag import open_bag
    from treeloc.io.survey import bag_path

    try:
        reader = open_bag(bag_path(src.path))
    except InputError:
        return []
    try:
        return ["topics:"] + [
            f"  {n}  {i.msgtype}  {i.msgcount} messages" for n, i in sorted(reader.topics.items())
        ]
    finally:
        reader.close()
