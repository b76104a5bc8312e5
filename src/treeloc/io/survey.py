"""Surveys in every accepted form (CONTRACT: a survey; vehicle logs and other point formats).

* a folder holding ``points.laz`` / ``points.las`` / ``points.ply`` / ``points.pcd`` and
  ``trajectory.csv`` (or ``trajectory.txt`` / ``trajectory.tum``, any trajectory form);
* ``POINTS -t TRAJECTORY``: a LAS/LAZ, PLY or PCD file with a per-point time, and a trajectory
  CSV (Euler or quaternion) or TUM file;
* a ROS 2 bag (a folder with ``metadata.yaml`` and ``.db3`` or ``.mcap`` files, or one such
  file alone) or a ROS 1 ``.bag`` file (see :mod:`treeloc.io.bag`); a folder holding one
  ``.bag`` and no points file is that bag.

Validation happens here, once, at the edge: every problem is an :class:`InputError` naming the
file and the problem in one line. Points that are not in time order are sorted (stably), so the
pipeline's time-based cuts into row passes are never wrong.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from enum import StrEnum
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from treeloc.errors import InputError
from treeloc.io.validate import check_points, check_points_near_trajectory, check_trajectory
from treeloc.survey import Survey, Trajectory

#: points may stamp up to this far outside the trajectory's span (one scan at 10 Hz)
TIME_TOLERANCE_S = 0.1
POINT_NAMES = ("points.laz", "points.las", "points.ply", "points.pcd")
TRAJECTORY_NAMES = ("trajectory.csv", "trajectory.txt", "trajectory.tum")


class SurveyForm(StrEnum):
    """The forms a survey can take."""

    FOLDER = "folder (points + trajectory)"
    FILES = "points file + trajectory"
    ROS2_BAG = "ROS 2 bag"
    ROS1_BAG = "ROS 1 bag"


@dataclass(frozen=True)
class SurveySource:
    """A survey on disk and the options that say how to read it (one per CLI survey argument).

    Attributes
    ----------
    path : a survey folder, a points file, a ROS 2 bag folder or a ROS 1 ``.bag``.
    trajectory : the trajectory file, with a points file (``-t``).
    scan_topic, odom_topic : bag topics (default: found by message type).
    extrinsic : the scanner's pose in the body frame, ``x, y, z, roll, pitch, yaw`` (m, rad,
        ``R = Rz Ry Rx``), for a bag without ``/tf_static``.
    sensor_side : +1 right, -1 left; None: from a bag's mounting, else right.
    """

    path: Path
    trajectory: Path | None = None
    scan_topic: str | None = None
    odom_topic: str | None = None
    extrinsic: tuple[float, float, float, float, float, float] | None = None
    sensor_side: int | None = None

    def load(self) -> Survey:
        """Read and validate the survey (see :func:`load_survey`)."""
        return load_source(self)


def parse_extrinsic(text: str) -> tuple[float, float, float, float, float, float]:
    """``"x,y,z,roll,pitch,yaw"`` (m, rad) -> 6 floats; InputError naming ``--extrinsic``."""
    parts = [p for p in text.replace(" ", ",").split(",") if p]
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        raise InputError(
            Path("--extrinsic"), f"{text!r} is not six numbers x,y,z,roll,pitch,yaw"
        ) from None
    if len(values) != 6 or not all(np.isfinite(values)):
        raise InputError(
            Path("--extrinsic"), f"{text!r} is not six finite numbers x,y,z,roll,pitch,yaw"
        )
    return values  # type: ignore[return-value]


def survey_form(path: Path, trajectory: Path | None = None) -> SurveyForm:
    """Which form ``path`` is (InputError when it is none)."""
    from treeloc.io.bag import is_ros1_bag, is_ros2_bag

    path = Path(path)
    if not path.exists():
        raise InputError(path, "no such file or folder")
    if is_ros2_bag(path):
        return SurveyForm.ROS2_BAG
    if is_ros1_bag(path):
        return SurveyForm.ROS1_BAG
    if path.is_file() and path.suffix.lower() in (".db3", ".mcap"):
        return SurveyForm.ROS2_BAG  # one storage file, with or without its metadata.yaml
    if path.is_dir():
        if _lone_bag(path) is not None:
            return SurveyForm.ROS1_BAG
        return SurveyForm.FOLDER
    return SurveyForm.FILES


def _lone_bag(folder: Path) -> Path | None:
    """The one ``.bag`` of a folder that holds no points file, else None."""
    if any((folder / n).is_file() for n in POINT_NAMES):
        return None
    bags = sorted(folder.glob("*.bag"))
    return bags[0] if len(bags) == 1 else None


def bag_path(path: Path) -> Path:
    """The path to hand the bag reader: the bag folder, or the ``.bag`` file."""
    path = Path(path)
    if (
        path.is_file()
        and path.suffix.lower() in (".db3", ".mcap")
        and (path.parent / "metadata.yaml").is_file()
    ):
        return path.parent
    if path.is_dir() and not (path / "metadata.yaml").is_file():
        lone = _lone_bag(path)
        if lone is not None:
            return lone
    return path


def resolve_survey(survey: str | Path, trajectory: str | Path | None = None) -> tuple[Path, Path]:
    """The (points, trajectory) files of a survey folder, or of the files named directly."""
    survey = Path(survey)
    if survey.is_dir():
        if trajectory is not None:
            raise InputError(survey, "a survey folder already holds its trajectory; drop -t")
        points = next((survey / n for n in POINT_NAMES if (survey / n).is_file()), None)
        if points is None:
            raise InputError(
                survey, f"survey folder has no {', '.join(POINT_NAMES)}, and is not a ROS bag"
            )
        traj = next((survey / n for n in TRAJECTORY_NAMES if (survey / n).is_file()), None)
        if traj is None:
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


def in_time_order(
    xyz: NDArray[np.float64], time: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.int64] | None]:
    """Points sorted by time (stable); the permutation applied, or None when already sorted."""
    if time.size < 2 or bool(np.all(time[1:] >= time[:-1])):
        return xyz, time, None
    order = np.argsort(time, kind="stable")
    return xyz[order], time[order], order


def load_survey(
    survey: str | Path | SurveySource,
    trajectory: str | Path | None = None,
    sensor_side: int | None = None,
    *,
    scan_topic: str | None = None,
    odom_topic: str | None = None,
    extrinsic: tuple[float, float, float, float, float, float] | None = None,
) -> Survey:
    """Read and validate a survey in any form.

    Parameters
    ----------
    survey : a folder, a points file (with ``trajectory``), a bag, or a :class:`SurveySource`
        (whose fields then win over the other arguments that are left at None).
    trajectory : the trajectory file for a points file.
    sensor_side : +1 right, -1 left; None: a bag's mounting decides, otherwise right.
    scan_topic, odom_topic, extrinsic : bag options (see :class:`SurveySource`).

    Returns
    -------
    Survey : float64 coordinates relative to ``origin`` (the first trajectory position rounded
        to the metre), points in time order.
    """
    return load_source(
        as_source(
            survey,
            trajectory,
            sensor_side,
            scan_topic=scan_topic,
            odom_topic=odom_topic,
            extrinsic=extrinsic,
        )
    )


def as_source(
    survey: str | Path | SurveySource,
    trajectory: str | Path | None = None,
    sensor_side: int | None = None,
    *,
    scan_topic: str | None = None,
    odom_topic: str | None = None,
    extrinsic: tuple[float, float, float, float, float, float] | None = None,
) -> SurveySource:
    """The :class:`SurveySource` of :func:`load_survey`'s arguments."""
    if isinstance(survey, SurveySource):
        src = survey
        if trajectory is not None and src.trajectory is None:
            src = replace(src, trajectory=Path(trajectory))
        if sensor_side is not None and src.sensor_side is None:
            src = replace(src, sensor_side=sensor_side)
    else:
        src = SurveySource(
            Path(survey),
            None if trajectory is None else Path(trajectory),
            scan_topic,
            odom_topic,
            extrinsic,
            sensor_side,
        )
    return src


def _check_bag_options(src: SurveySource, form: SurveyForm) -> None:
    given = [
        n
        for n, v in (
            ("--scan-topic", src.scan_topic),
            ("--odom-topic", src.odom_topic),
            ("--extrinsic", src.extrinsic),
        )
        if v is not None
    ]
    if given and form not in (SurveyForm.ROS1_BAG, SurveyForm.ROS2_BAG):
        raise InputError(
            src.path, f"{', '.join(given)} apply to ROS bags only; this is a {form.value}"
        )


def load_source(src: SurveySource) -> Survey:
    """Read and validate the survey ``src`` names (see :func:`load_survey`)."""
    form = survey_form(src.path, src.trajectory)
    _check_bag_options(src, form)
    if form in (SurveyForm.ROS1_BAG, SurveyForm.ROS2_BAG):
        return _load_bag(src)
    return _load_points(src)


def _load_bag(src: SurveySource) -> Survey:
    return load_bag_survey(src)[0]


def load_bag_survey(src: SurveySource):  # type: ignore[no-untyped-def]
    """A bag as a :class:`Survey`, with the reader's :class:`treeloc.io.bag.BagReport`."""
    from treeloc.io.bag import bag_files, read_bag

    if src.trajectory is not None:
        raise InputError(src.path, "a ROS bag holds its own poses; drop -t")
    path = bag_path(src.path)
    b = read_bag(path, src.scan_topic, src.odom_topic, src.extrinsic)
    check_trajectory(path, b.trajectory)
    check_points_near_trajectory(path, b.xyz, b.trajectory, path)
    xyz, t, _ = in_time_order(b.xyz, b.time)
    survey = Survey(
        xyz=xyz,
        gps_time=t,
        trajectory=b.trajectory,
        origin=b.origin,
        sensor_side=b.sensor_side if src.sensor_side is None else src.sensor_side,
        sources=tuple(str(p) for p in bag_files(path)),
    )
    return survey, b.report


def _load_points(src: SurveySource) -> Survey:
    from treeloc.io.clouds import read_point_file

    points_path, traj_path = resolve_survey(src.path, src.trajectory)
    traj, origin = survey_trajectory(traj_path)
    xyz, gps_time, _ = read_point_file(points_path, origin=origin)
    check_points(points_path, xyz, origin)
    check_points_near_trajectory(points_path, xyz, traj, traj_path)
    outside = int(np.count_nonzero(outside_trajectory(gps_time, traj)))
    if outside:
        raise outside_error(points_path, outside, len(gps_time), traj, traj_path)
    xyz, gps_time, _ = in_time_order(xyz, gps_time)
    return Survey(
        xyz=xyz,
        gps_time=gps_time,
        trajectory=traj,
        origin=origin,
        sensor_side=1 if src.sensor_side is None else src.sensor_side,
        sources=(str(points_path), str(traj_path)),
    )


def survey_trajectory(traj_path: Path) -> tuple[Trajectory, NDArray[np.float64]]:
    """A points file's trajectory relative to the survey origin (its first position rounded to
    the metre), and that origin; checked (:func:`treeloc.io.validate.check_trajectory`)."""
    from treeloc.io.trajectory import read_trajectory

    traj0 = read_trajectory(traj_path, origin=np.zeros(3))
    origin = np.round(traj0.xyz[0])
    traj = replace(traj0, xyz=traj0.xyz - origin)
    check_trajectory(traj_path, traj)
    return traj, origin


def outside_trajectory(gps_time: NDArray[np.float64], traj: Trajectory) -> NDArray[np.bool_]:
    """Which points lie outside the trajectory's span (by more than :data:`TIME_TOLERANCE_S`)."""
    t0, t1 = traj.time[0] - TIME_TOLERANCE_S, traj.time[-1] + TIME_TOLERANCE_S
    return (gps_time < t0) | (gps_time > t1)  # type: ignore[no-any-return]


def count_outside_trajectory(gps_time: NDArray[np.float64], traj: Trajectory) -> int:
    """How many of :func:`outside_trajectory`'s points there are (two reductions when none)."""
    t0, t1 = traj.time[0] - TIME_TOLERANCE_S, traj.time[-1] + TIME_TOLERANCE_S
    if gps_time.size == 0 or (gps_time.min() >= t0 and gps_time.max() <= t1):
        return 0  # the usual case, without a mask of every point (NaN: counted below)
    return int(np.count_nonzero(outside_trajectory(gps_time, traj)))


def outside_error(
    points_path: Path, n_outside: int, n_points: int, traj: Trajectory, traj_path: Path
) -> InputError:
    """The one-line error of a points file with points outside the trajectory's span."""
    return InputError(
        points_path,
        f"{n_outside} of {n_points} points have GPS times outside the trajectory's span "
        f"[{traj.time[0]:.3f}, {traj.time[-1]:.3f}] s (from {traj_path.name})",
    )
