"""``treeloc convert`` and ``treeloc info``: any accepted survey -> the contract's folder form,
and a description of what a survey holds."""

from __future__ import annotations

from pathlib import Path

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
        f"extent: x {lo[0]:.2f} .. {hi[0]:.2f}, y {lo[1]:.2f} .. {hi[1]:.2f}, z {lo[2]:.2f} .. {hi[2]:.2f} m",
        f"sensor side: {'right' if s.sensor_side > 0 else 'left'}",
    ]


def describe_survey(src: SurveySource) -> tuple[list[str], InputError | None]:
    """Lines describing what ``src`` holds (form, topics, counts, spans, frames, mounting,
    points), and the problem that stops it being read, if any."""
    form = survey_form(src.path, src.trajectory)
    lines = [f"survey: {src.path}"]
    try:
        if form in (SurveyForm.ROS1_BAG, SurveyForm.ROS2_BAG):
            survey, report = load_bag_survey(src)
            lines += report.lines()
            lines += _survey_lines(survey)[2:3]  # the extent; the rest is in the report
            if src.sensor_side is not None:
                lines.append(
                    f"sensor side: {'right' if src.sensor_side > 0 else 'left'} (--sensor-side)"
                )
            return lines, None
        from treeloc.io.trajectory import trajectory_form

        points, traj = resolve_survey(src.path, src.trajectory)
        lines += [
            f"form: {form.value}",
            f"points file: {points}",
            f"trajectory file: {traj} ({trajectory_form(traj)})",
        ]
        lines += _survey_lines(load_source(src))
        return lines, None
    except InputError as exc:
        if form in (SurveyForm.ROS1_BAG, SurveyForm.ROS2_BAG):
            lines += _bag_topics(src)
        return lines, exc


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
