"""Survey folders: ``points.laz`` (or ``.las``) and ``trajectory.csv`` (CONTRACT: a survey).

Validation happens here, once, at the edge: every problem is an :class:`InputError` naming the
file and the problem in one line.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from treeloc.errors import InputError
from treeloc.io.las import read_points
from treeloc.io.trajectory import read_trajectory
from treeloc.io.validate import check_points_near_trajectory, check_trajectory
from treeloc.survey import Survey

#: points may stamp up to this far outside the trajectory's span (one scan at 10 Hz)
TIME_TOLERANCE_S = 0.1


def resolve_survey(survey: str | Path, trajectory: str | Path | None = None) -> tuple[Path, Path]:
    """The (points, trajectory) files of a survey folder, or of the files named directly."""
    survey = Path(survey)
    if survey.is_dir():
        if trajectory is not None:
            raise InputError(survey, "a survey folder already holds its trajectory; drop -t")
        candidates = [survey / "points.laz", survey / "points.las"]
        points = next((p for p in candidates if p.is_file()), None)
        if points is None:
            raise InputError(survey, "survey folder has no points.laz or points.las")
        traj = survey / "trajectory.csv"
        if not traj.is_file():
            raise InputError(survey, "survey folder has no trajectory.csv")
        return points, traj
    if not survey.exists():
        raise InputError(survey, "no such file or folder")
    if trajectory is None:
        traj = survey.with_name("trajectory.csv")
        if not traj.is_file():
            raise InputError(survey, "no trajectory given (use -t TRAJECTORY)")
        return survey, traj
    return survey, Path(trajectory)


def load_survey(
    survey: str | Path, trajectory: str | Path | None = None, sensor_side: int = 1
) -> Survey:
    """Read and validate a survey.

    The origin is the first trajectory position rounded to the metre; every coordinate is held
    relative to it in float64, so nothing downstream sees UTM-sized numbers.
    """
    points_path, traj_path = resolve_survey(survey, trajectory)
    traj0 = read_trajectory(traj_path, origin=np.zeros(3))
    origin = np.round(traj0.xyz[0])
    traj = read_trajectory(traj_path, origin=origin)
    check_trajectory(traj_path, traj)
    xyz, gps_time, _ = read_points(points_path, origin=origin)
    check_points_near_trajectory(points_path, xyz, traj, traj_path)
    t0, t1 = traj.time[0] - TIME_TOLERANCE_S, traj.time[-1] + TIME_TOLERANCE_S
    outside = (gps_time < t0) | (gps_time > t1)
    if outside.any():
        n = int(outside.sum())
        raise InputError(
            points_path,
            f"{n} of {len(gps_time)} points have GPS times outside the trajectory's span "
            f"[{traj.time[0]:.3f}, {traj.time[-1]:.3f}] s (from {traj_path.name})",
        )
    return Survey(
        xyz=xyz,
        gps_time=gps_time,
        trajectory=traj,
        origin=origin,
        sensor_side=sensor_side,
        sources=(str(points_path), str(traj_path)),
    )
