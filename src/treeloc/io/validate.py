"""Checks of inputs at the edge, shared by the readers: one :class:`InputError` per problem.

Each check names the file and says what a user can act on (a scale that cannot be right, a
file that ends early, yaw that looks like degrees), never a library's internals. Numbers in
messages are plain (``442443.494``, not ``np.float64(442443.494)``): use :func:`num`.
"""

from __future__ import annotations

import math
import struct
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from treeloc.errors import InputError

if TYPE_CHECKING:
    from treeloc.config import TreelocConfig
    from treeloc.survey import Survey, Trajectory

#: coarsest usable LAS coordinate scale (m): a tree's 0.2 m slices need finer coordinates
MAX_LAS_SCALE_M = 0.1
#: largest plausible coordinate magnitude (m): beyond it a header's scale or offset is wrong
MAX_COORDINATE_M = 1e8
#: points farther than this from every trajectory position cannot have been scanned by it (m)
MAX_POINT_DISTANCE_M = 1000.0
#: points all closer together than this are "one spot" (m)
MIN_POINT_SPREAD_M = 0.01
#: a vehicle whose positions span less than this did not move (m)
MIN_TRAJECTORY_SPREAD_M = 0.5
#: slower than this, the direction of travel says nothing about the heading (m/s)
MIN_HEADING_SPEED_M_S = 0.2
#: yaw read as radians that misses the line of travel by this much on average is not radians
DEGREES_MISFIT_RAD = 0.3
#: ... and if read as degrees it follows the line of travel this closely, it is degrees
RADIANS_FIT_RAD = 0.15

_LAS_SIGNATURE = b"LASF"
_LAS_MIN_HEADER_BYTES = 227  # LAS 1.0-1.2 header


def num(v: Any) -> str:
    """A number as plain text for a message: ``442443.494``, ``7``, ``nan``, ``inf``."""
    v = v.item() if isinstance(v, np.generic) else v
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else str(v)
    return str(v)


def _numbers(values: NDArray[np.float64]) -> str:
    return ", ".join(num(float(v)) for v in values)


# ---------------------------------------------------------------- LAS / LAZ


def read_las(path: Path) -> Any:
    """Read a LAS/LAZ file with laspy, with one-line errors for every way it can be bad.

    Checks, in order: the ``LASF`` signature; a header that is complete and parses; a file that
    is not shorter than its header says (truncated or incomplete); point data that decodes;
    at least one point; scales and offsets that are finite, positive and usable. (Which field
    holds the time is the reader's business.)

    Returns
    -------
    The ``laspy.LasData``.
    """
    import laspy

    header = check_las_file(path)
    try:
        las = laspy.read(path)
    except Exception as exc:  # noqa: BLE001  (lazrs/laspy errors have no common base)
        raise las_decode_error(path, header, exc) from None
    if len(las.points) == 0:
        raise InputError(path, "holds no points")
    check_las_header(
        path, np.asarray(header.scales, np.float64), np.asarray(header.offsets, np.float64)
    )
    return las


def check_las_file(path: Path) -> Any:
    """The checks of :func:`read_las` that need no point decoded: the signature, a complete
    header that parses, a file not shorter than its header says. Returns the ``LasHeader``."""
    import laspy

    try:
        with path.open("rb") as fh:
            head = fh.read(_LAS_MIN_HEADER_BYTES)
        size = path.stat().st_size
    except OSError as exc:
        raise InputError(path, f"cannot be read ({exc.strerror})") from None
    if not head.startswith(_LAS_SIGNATURE):
        raise InputError(path, "not a LAS/LAZ file (it does not start with 'LASF')")
    if len(head) < _LAS_MIN_HEADER_BYTES:
        raise InputError(
            path,
            f"truncated or incomplete file (only {size} bytes: the LAS header alone needs "
            f"{_LAS_MIN_HEADER_BYTES})",
        )
    offset_to_points = struct.unpack_from("<I", head, 96)[0]
    if size < offset_to_points:
        raise InputError(
            path,
            f"truncated or incomplete file ({size} bytes; its header says the points start at byte "
            f"{offset_to_points})",
        )
    try:
        with laspy.open(path) as reader:
            header = reader.header
    except Exception as exc:  # laspy raises many types for a damaged header
        raise InputError(path, f"damaged LAS header ({_short(exc)})") from None
    n_promised = int(header.point_count)
    if not header.are_points_compressed:
        expected = offset_to_points + n_promised * header.point_format.size
        if size < expected:
            raise InputError(
                path,
                f"truncated or incomplete file ({size} bytes; its header promises {n_promised} "
                f"points, {expected} bytes)",
            )
    return header


def las_decode_error(path: Path, header: Any, exc: BaseException | None) -> InputError:
    """The one-line error of point data that does not decode (or ends early: ``exc`` None)."""
    if header.are_points_compressed or exc is None:
        what = "compressed point data" if header.are_points_compressed else "point data"
        return InputError(
            path,
            f"truncated or incomplete file (its header promises {int(header.point_count)} "
            f"points; the {what} ends early or is damaged)",
        )
    return InputError(path, f"not a readable LAS/LAZ file ({_short(exc)})")


def _short(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    return text[:160]


def check_las_header(path: Path, scales: NDArray[np.float64], offsets: NDArray[np.float64]) -> None:
    """Scales finite and in (0, :data:`MAX_LAS_SCALE_M`]; offsets finite and plausible."""
    axes = "XYZ"
    for k in range(3):
        s, o = float(scales[k]), float(offsets[k])
        if not math.isfinite(s) or s <= 0:
            raise InputError(
                path,
                f"the LAS header's {axes[k]} scale is {num(s)}: it must be a positive number of "
                "metres per unit (usually 0.001)",
            )
        if s > MAX_LAS_SCALE_M:
            raise InputError(
                path,
                f"the LAS header's {axes[k]} scale is {num(s)} m: coarser than "
                f"{num(MAX_LAS_SCALE_M)} m cannot resolve trees (usually 0.001)",
            )
        if not math.isfinite(o) or abs(o) > MAX_COORDINATE_M:
            raise InputError(
                path, f"the LAS header's {axes[k]} offset is {num(o)}: not a coordinate in metres"
            )


def check_points(path: Path, xyz: NDArray[np.float64], origin: NDArray[np.float64]) -> None:
    """Coordinates finite, plausible and not all at one spot.

    Parameters
    ----------
    xyz : (N, 3) metres relative to ``origin``.
    origin : (3,) the offset removed.
    """
    lo, hi = point_bounds(xyz)
    check_point_bounds(path, lo + origin, hi + origin, xyz.shape[0])


def point_bounds(xyz: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Per-axis (min, max) of (N, D) points, NaN where an axis holds one; column by column
    (``min(axis=0)`` of a C-ordered (N, 3) array is several times slower)."""
    lo = np.array([xyz[:, k].min() for k in range(xyz.shape[1])], dtype=np.float64)
    hi = np.array([xyz[:, k].max() for k in range(xyz.shape[1])], dtype=np.float64)
    return lo, hi


def check_point_bounds(
    path: Path, lo: NDArray[np.float64], hi: NDArray[np.float64], n_points: int
) -> None:
    """:func:`check_points` from the points' bounds alone (``lo``, ``hi``: (3,) absolute
    per-axis min and max, NaN if any coordinate is), e.g. gathered over a file's chunks."""
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        raise InputError(path, "coordinates hold NaN or inf")
    if max(np.abs(lo).max(), np.abs(hi).max()) > MAX_COORDINATE_M:
        raise InputError(
            path,
            f"coordinates reach ({_numbers(np.where(np.abs(lo) > np.abs(hi), lo, hi))}) m: the LAS "
            "header's scale or offset is wrong",
        )
    if float((hi - lo).max()) < MIN_POINT_SPREAD_M:
        raise InputError(
            path,
            f"all {n_points} points are at one spot ({_numbers(lo)}): the coordinates are "
            "unset (or a LAS header's scale is 0)",
        )


def check_points_near_trajectory(
    points_path: Path, xyz: NDArray[np.float64], traj: Trajectory, traj_path: Path
) -> None:
    """Every point lies within :data:`MAX_POINT_DISTANCE_M` of the trajectory's bounding box.

    A LiDAR on the vehicle cannot see farther; points beyond are a header error or a
    trajectory in another frame (and would make the ground grid of a row pass enormous).
    """
    n = count_far_from_trajectory(xyz, traj)
    if n:
        raise far_from_trajectory_error(points_path, n, xyz.shape[0], traj_path)


def count_far_from_trajectory(
    xyz: NDArray[np.float64],
    traj: Trajectory,
    bounds: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None,
) -> int:
    """How many points lie beyond :func:`check_points_near_trajectory`'s reach (``bounds``:
    the points' per-axis min and max where known already, e.g. from the LAS reader)."""
    t_lo, t_hi = point_bounds(traj.xyz[:, :2])
    lo, hi = t_lo - MAX_POINT_DISTANCE_M, t_hi + MAX_POINT_DISTANCE_M
    if xyz.shape[0] == 0:
        return 0
    p_lo, p_hi = point_bounds(xyz[:, :2]) if bounds is None else (bounds[0][:2], bounds[1][:2])
    if bool(np.all(p_lo >= lo) and np.all(p_hi <= hi)):
        return 0  # the usual case, without a test of every point
    return int(np.count_nonzero(np.any((xyz[:, :2] < lo) | (xyz[:, :2] > hi), axis=1)))


def far_from_trajectory_error(
    points_path: Path, n_far: int, n_points: int, traj_path: Path
) -> InputError:
    """The one-line error of :func:`check_points_near_trajectory` (``n_far`` of ``n_points``)."""
    return InputError(
        points_path,
        f"{n_far} of {n_points} points lie more than {num(MAX_POINT_DISTANCE_M)} m from the "
        f"trajectory in {traj_path.name}: are both in the same frame?",
    )


# ---------------------------------------------------------------- trajectories


def number_table_error(
    path: Path,
    n_fields: int,
    skip_lines: int = 1,
    delimiter: str | None = ",",
    fields_of: str = "the header",
    usecols: list[int] | None = None,
) -> InputError:
    """The first line of a table of numbers that cannot be read, as a message a user can act on.

    Called when numpy's reader failed: finds the first data line with the wrong number of
    fields or a field that is not a number.

    Parameters
    ----------
    n_fields : fields every line must have (the header's).
    skip_lines : lines before the data (a header, comments).
    delimiter : the field separator; None: runs of white space.
    fields_of : what says how many fields a line has (for the message).
    usecols : the (0-based) fields that must be numbers (default: all).
    """
    with path.open("r", encoding="utf-8-sig", errors="replace") as fh:
        for lineno, line in enumerate(fh, start=1):
            if lineno <= skip_lines or not line.strip() or line.lstrip().startswith("#"):
                continue
            if "\ufffd" in line:
                return InputError(path, f"line {lineno} is not text (bytes that are not UTF-8)")
            fields = line.rstrip("\r\n").split(delimiter)
            if len(fields) != n_fields:
                return InputError(
                    path, f"line {lineno} has {len(fields)} fields; {fields_of} has {n_fields}"
                )
            for k, f in enumerate(fields, start=1):
                if usecols is not None and k - 1 not in usecols:
                    continue
                try:
                    float(f.strip().strip('"'))  # a quoted number is a number
                except ValueError:
                    what = repr(f.strip()) if f.strip() else "an empty field"
                    return InputError(path, f"line {lineno}, field {k}: {what} is not a number")
    return InputError(path, "holds something that is not a number")


def check_trajectory(path: Path, traj: Trajectory) -> None:
    """The vehicle moved, and its yaw is in radians.

    Yaw may be unwrapped (a long survey's yaw can span more than 2 pi); yaw in degrees is told
    apart by the direction of travel: it follows the heading only when read as degrees.
    """
    lo, hi = point_bounds(traj.xyz[:, :2])
    spread = float((hi - lo).max())
    if spread < MIN_TRAJECTORY_SPREAD_M:
        duration = float(traj.time[-1] - traj.time[0])
        raise InputError(
            path,
            f"the vehicle did not move (its positions span {spread:.2f} m over {duration:.1f} s)",
        )
    yaw = traj.yaw
    span = float(np.ptp(yaw))
    if span <= 2 * np.pi + 0.1:
        return
    xy = traj.xyz[:, :2]
    as_rad = _heading_misfit(traj.time, xy, yaw)
    as_deg = _heading_misfit(traj.time, xy, np.deg2rad(yaw))
    if as_rad is None or as_deg is None:
        return  # too little motion to tell
    if as_rad > DEGREES_MISFIT_RAD and as_deg < RADIANS_FIT_RAD:
        raise InputError(
            path,
            f"yaw spans {span:.1f} (more than 2 pi) and follows the direction of travel only when "
            "read as degrees: yaw must be in radians",
        )


def _heading_misfit(
    t: NDArray[np.float64], xy: NDArray[np.float64], yaw: NDArray[np.float64]
) -> float | None:
    """Mean angle (rad) between the heading and the line of travel (either gear), or None.

    The line of travel is taken over steps of about a second, so position noise at high pose
    rates does not swamp it; steps slower than :data:`MIN_HEADING_SPEED_M_S` are skipped.
    """
    idx = np.unique(np.searchsorted(t, np.arange(t[0], t[-1], 1.0)))
    if idx.size < 3:
        return None
    step = np.diff(xy[idx], axis=0)
    speed = np.hypot(step[:, 0], step[:, 1]) / np.diff(t[idx])
    moving = speed > MIN_HEADING_SPEED_M_S
    if np.count_nonzero(moving) < 5:
        return None
    travel = np.arctan2(step[moving, 1], step[moving, 0])
    d = np.angle(np.exp(2j * (yaw[idx[:-1]][moving] - travel))) / 2  # modulo pi: either gear
    return float(np.mean(np.abs(d)))


# ---------------------------------------------------------------- results


def no_trees_error(
    survey: Survey, result: Any, cfg: TreelocConfig, what: str = "a map"
) -> InputError:
    """Why a survey yielded no trees, naming the file to look at.

    Parameters
    ----------
    survey : the survey as loaded (``sources`` = points file, trajectory file).
    result : its :class:`treeloc.pipeline.SurveyTrees` (no trees).
    what : what could not be made ("a map", "a localisation").
    """
    points = Path(survey.sources[0]) if survey.sources else Path("survey")
    traj_path = Path(survey.sources[1]) if len(survey.sources) > 1 else points
    rc = cfg.rows
    if not result.passes:
        traj = survey.trajectory
        length = float(np.hypot(*np.diff(traj.xyz[:, :2], axis=0).T).sum())
        return InputError(
            traj_path,
            f"no row pass found, so no {what}: no straight stretch of at least "
            f"{num(rc.min_row_length_m)} m at over {num(rc.min_speed_m_s)} m/s with a steady "
            f"heading (the vehicle travelled {length:.1f} m; is yaw in radians?)",
        )
    n_band = sum(int(p.n_band_points) for p in result.passes)
    found = f"{len(result.passes)} row pass(es) found but no trees in them, so no {what}"
    if n_band == 0:  # nothing beside the vehicle where the LiDAR is said to look
        side, other = ("right", "left") if survey.sensor_side > 0 else ("left", "right")
        return InputError(
            points,
            f"{found}: no points beside the vehicle on its {side}; does the LiDAR look {other} "
            f"(--sensor-side {other})?",
        )
    return InputError(
        points,
        f"{found} ({n_band} points beside the vehicle): do the points and the trajectory share a "
        "frame and a clock?",
    )
