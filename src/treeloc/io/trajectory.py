"""Trajectories: CSV with Euler angles or quaternions, and TUM files (CONTRACT: a survey).

Accepted forms, recognised by content, not by file name:

* CSV with a header holding at least ``time,x,y`` and either ``yaw`` (``z``, ``roll``, ``pitch``
  optional, 0 when absent) or ``qx,qy,qz,qw`` (``z`` optional), in any column order. Names are
  case-insensitive; a UTF-8 byte-order mark, CRLF line ends, quoted names and ``;`` or tab
  delimiters (spreadsheet exports) are tolerated.
* TUM (``timestamp tx ty tz qx qy qz qw``, whitespace-separated, ``#`` comments): a file whose
  first line that is not a comment holds 8 numbers and no header.

Angles: yaw is counter-clockwise from +x, in radians; a quaternion's roll, pitch and yaw are the
angles of ``R = Rz(yaw) Ry(pitch) Rx(roll)`` (:func:`rpy_from_quaternions`).
"""

from __future__ import annotations

import re
import warnings
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from treeloc.errors import InputError
from treeloc.io.atomic import atomic_path
from treeloc.io.validate import num, number_table_error
from treeloc.survey import Trajectory

#: the columns :func:`write_trajectory` writes (the contract's Euler CSV)
COLUMNS = ("time", "x", "y", "z", "roll", "pitch", "yaw")
QUATERNION = ("qx", "qy", "qz", "qw")
POSE_COLUMNS = (*COLUMNS, *QUATERNION)
TUM_FIELDS = 8

_NUMBER = re.compile(r"^[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?$|^[+-]?(nan|inf)$", re.IGNORECASE)


def rpy_from_quaternions(quat: NDArray[np.float64]) -> NDArray[np.float64]:
    """Roll, pitch, yaw of unit quaternions.

    Parameters
    ----------
    quat : (M, 4) float64, ``qx, qy, qz, qw`` (scalar last; normalised here).

    Returns
    -------
    rpy : (M, 3) float64 radians, with ``R = Rz(yaw) Ry(pitch) Rx(roll)``; yaw unwrapped so it
        is continuous along the trajectory.
    """
    q = np.asarray(quat, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    x, y, z, w = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    # The ZYX angles in closed form (scipy's Rotation.as_euler("ZYX") to ~1e-15 rad, without
    # importing scipy.spatial, ~0.12 s). At pitch +-90 deg (never a ground vehicle's) roll and
    # yaw share one angle: scipy puts it all in yaw, this splits it by the formulas.
    roll = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2.0 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return np.column_stack([roll, pitch, np.unwrap(yaw)])


def quaternions_from_rpy(rpy: NDArray[np.float64]) -> NDArray[np.float64]:
    """(M, 4) quaternions ``qx, qy, qz, qw`` of (M, 3) roll, pitch, yaw (radians, ZYX)."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_euler("ZYX", np.asarray(rpy)[:, ::-1]).as_quat()


def _is_number(token: str) -> bool:
    return bool(_NUMBER.match(token))


def _bytes(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except OSError as exc:
        raise InputError(path, f"cannot read ({exc.strerror})") from None


def _text(path: Path, raw: bytes | None = None) -> str:
    raw = _bytes(path) if raw is None else raw
    try:
        text = raw.decode("utf-8-sig")  # drops a spreadsheet's byte-order mark
    except UnicodeDecodeError:
        raise InputError(path, "is not a text (UTF-8) trajectory file") from None
    return text.replace("\r\n", "\n").replace("\r", "\n")


def _first_data_line(lines: list[str]) -> int | None:
    for i, line in enumerate(lines):
        s = line.strip()
        if s and not s.startswith("#"):
            return i
    return None


def _delimiter(header: str) -> str:
    for d in (",", ";", "\t"):
        if d in header:
            return d
    return ","


def _loadtxt(
    path: Path,
    body: list[str],
    delimiter: str | None,
    comments: str | None,
    skip_lines: int = 0,
    n_fields: int | None = None,
    fields_of: str = "the header",
    usecols: list[int] | None = None,
) -> NDArray[np.float64]:
    """The numbers of the lines ``body`` (the file from line ``skip_lines + 1`` on), as an array
    (only the columns ``usecols``, when given: the others may hold anything).

    The lines are read as they are: joining them into one text for a StringIO (4 bytes a
    character) would hold several copies of a long trajectory at once.
    """
    if not any(line.strip() for line in body):
        return np.empty((0, 0))
    try:
        with warnings.catch_warnings():  # comments alone are "no poses", said by the caller
            warnings.simplefilter("ignore", UserWarning)
            return np.loadtxt(
                body,
                delimiter=delimiter,
                comments=comments,
                ndmin=2,
                dtype=np.float64,
                usecols=usecols,
                quotechar='"' if delimiter is not None else None,  # "1.5": a spreadsheet's
            )
    except ValueError:  # numpy's wording is about its own arguments: find the line instead
        if n_fields is None:
            first = next(line for line in body if line.strip())
            n_fields = len(first.strip().split(delimiter))
        raise number_table_error(
            path, n_fields, skip_lines, delimiter, fields_of, usecols
        ) from None


def _fast_table(
    body: bytes, offset: int, delimiter: str, n_fields: int
) -> NDArray[np.float64] | None:
    """The numbers of a plain table, ``body[offset:]``, parsed from its bytes; None if it is not
    plain (blank lines, white space, comments, quotes, ``nan``, ragged lines...).

    The same numbers as :func:`_loadtxt` (both correctly rounded), several times faster: a
    numba kernel (:func:`treeloc.io._table_kernels.parse_table`) that hands the few numbers it
    cannot prove back to ``float()``. Whatever it does not accept goes to :func:`_loadtxt`,
    which reads it or says which line is wrong.
    """
    from treeloc.io._table_kernels import OK, parse_table

    buf = np.frombuffer(body, dtype=np.uint8, offset=offset)
    status, values, todo = parse_table(buf, ord(delimiter), n_fields)
    if status != OK:
        return None
    flat = values.reshape(-1)
    for k, a, b in todo.tolist():
        flat[k] = float(body[offset + a : offset + b])
    return values  # type: ignore[no-any-return]


def _fast_csv(path: Path, raw: bytes, origin: NDArray[np.float64]) -> Trajectory | None:
    """A CSV trajectory whose header is its first line and whose rows are plain numbers, read
    without decoding the file into text (:func:`_fast_table`); None for any other file (which
    :func:`read_trajectory`'s careful path reads, or rejects with its one-line error)."""
    if raw.startswith(b"\xef\xbb\xbf"):  # a spreadsheet's UTF-8 byte-order mark
        raw = raw[3:]
    if b"\r" in raw:
        raw = raw.replace(b"\r\n", b"\n").replace(b"\r", b"\n")
    end = raw.find(b"\n")
    if end < 0:
        return None
    try:
        first = raw[:end].decode("ascii")
    except UnicodeDecodeError:
        return None
    tokens = first.replace(",", " ").split()
    if not tokens or first.lstrip().startswith("#") or all(_is_number(t) for t in tokens):
        return None  # blank or a comment first, or a TUM file
    try:
        header, has_quat = _csv_header(path, first)
    except InputError:
        return None  # the careful path says what is wrong, in its own order
    data = _fast_table(raw, end + 1, _delimiter(first), len(header))
    if data is None:
        return None
    return _csv_trajectory(path, header, has_quat, data, origin)


def _fast_tum(path: Path, raw: bytes, origin: NDArray[np.float64]) -> Trajectory | None:
    """A TUM trajectory of plain lines (after any ``#`` lines at its top: one delimiter, a
    space, a tab or a comma, between its 8 numbers) read from its bytes (:func:`_fast_table`);
    None for any other file, which :func:`read_trajectory`'s careful path reads or rejects."""
    if b"\r" in raw:
        raw = raw.replace(b"\r\n", b"\n").replace(b"\r", b"\n")
    start = 0
    while raw.startswith(b"#", start):  # the comment lines TUM files often begin with
        end = raw.find(b"\n", start)
        if end < 0:
            return None
        start = end + 1
    end = raw.find(b"\n", start)
    line = raw[start : end if end >= 0 else len(raw)]
    for delimiter in (" ", "\t", ","):
        if line.count(delimiter.encode()) == TUM_FIELDS - 1:
            break
    else:
        return None
    try:
        if not all(_is_number(t) for t in line.decode("ascii").split(delimiter)):
            return None
    except UnicodeDecodeError:
        return None
    data = _fast_table(raw, start, delimiter, TUM_FIELDS)
    if data is None:
        return None
    return _build(path, data[:, 0], data[:, 1:4] - origin, quat=data[:, 4:8])


def trajectory_form(path: str | Path) -> str:
    """Which accepted form a trajectory file is in (``TUM``, ``CSV (yaw)``,
    ``CSV (qx,qy,qz,qw)``)."""
    path = Path(path)
    lines = _text(path).split("\n")
    first = _first_data_line(lines)
    if first is None:
        return "empty"
    tokens = lines[first].replace(",", " ").split()
    if all(_is_number(t) for t in tokens):
        return "TUM"
    header = [h.strip().strip("\"'").lower() for h in lines[first].split(_delimiter(lines[first]))]
    return "CSV (qx,qy,qz,qw)" if all(q in header for q in QUATERNION) else "CSV (yaw)"


def read_trajectory(path: str | Path, origin: NDArray[np.float64] | None = None) -> Trajectory:
    """Read and validate a trajectory in any accepted form (see the module docstring).

    Parameters
    ----------
    path : the CSV or TUM file.
    origin : (3,) float64 offset subtracted from every position (default: none).

    Returns
    -------
    Trajectory : times (M,) s, strictly increasing; positions (M, 3) m relative to ``origin``;
        roll, pitch, yaw (M, 3) rad.

    Raises
    ------
    InputError : one line naming ``path`` and the problem.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "is a folder, not a file" if path.is_dir() else "no such file")
    origin = np.zeros(3) if origin is None else np.asarray(origin, dtype=np.float64)
    raw = _bytes(path)
    fast = _fast_csv(path, raw, origin)
    if fast is None:
        fast = _fast_tum(path, raw, origin)
    if fast is not None:
        return fast
    lines = _text(path, raw).split("\n")
    del raw
    first = _first_data_line(lines)
    if first is None:
        raise InputError(path, "is empty")
    tokens = lines[first].replace(",", " ").split()
    if all(_is_number(t) for t in tokens):
        if len(tokens) != TUM_FIELDS:
            raise InputError(
                path,
                f"has no header and {len(tokens)} numbers per line: not a CSV with a header "
                f"(time,x,y,...) nor a TUM file (timestamp tx ty tz qx qy qz qw)",
            )
        delim = "," if "," in lines[first] else None
        data = _loadtxt(path, lines[first:], delim, "#", first, TUM_FIELDS, "a TUM line")
        if data.shape[1] != TUM_FIELDS:
            raise InputError(path, f"TUM rows need {TUM_FIELDS} numbers, some have {data.shape[1]}")
        t, xyz, quat = data[:, 0], data[:, 1:4], data[:, 4:8]
        return _build(path, t, xyz - origin, quat=quat)
    return _read_csv(path, lines, first, origin)


def _read_csv(path: Path, lines: list[str], first: int, origin: NDArray[np.float64]) -> Trajectory:
    header, has_quat = _csv_header(path, lines[first])
    delim = _delimiter(lines[first])
    body = lines[first + 1 :]
    # only the pose's columns are read: others (a GNSS fix status, a comment) may be text
    used = [i for i, h in enumerate(header) if h in POSE_COLUMNS]
    if len(used) == len(header):
        data = _loadtxt(path, body, delim, None, first + 1, len(header))
    else:  # numpy does not check the other fields' count: every line must have the header's
        data = _loadtxt(path, body, delim, None, first + 1, len(header), usecols=used)
        if any(ln.count(delim) != len(header) - 1 for ln in body if ln.strip()):
            raise number_table_error(path, len(header), first + 1, delim, usecols=used)
        header = [header[i] for i in used]
    if data.size == 0:
        raise InputError(path, "needs at least two poses")
    if data.shape[1] != len(header):
        raise InputError(path, f"rows have {data.shape[1]} fields, header has {len(header)}")
    return _csv_trajectory(path, header, has_quat, data, origin)


def _csv_header(path: Path, line: str) -> tuple[list[str], bool]:
    """A CSV header line's column names (lower case) and whether it holds a quaternion; checked
    (no name twice; time,x,y and yaw or qx,qy,qz,qw present)."""
    delim = _delimiter(line)
    header = [h.strip().strip('"').strip("'").strip().lower() for h in line.split(delim)]
    dup = sorted({h for h in header if h and header.count(h) > 1})
    if dup:
        raise InputError(path, f"column(s) {', '.join(dup)} appear twice in the header")
    need = ["time", "x", "y"]
    has_quat = all(q in header for q in QUATERNION)
    if not has_quat:
        need.append("yaw")
    missing = [c for c in need if c not in header]
    if missing:
        raise InputError(
            path,
            f"missing column(s) {', '.join(missing)} (need time,x,y and yaw, or time,x,y and "
            f"qx,qy,qz,qw; header: {','.join(header)})",
        )
    return header, has_quat


def _csv_trajectory(
    path: Path,
    header: list[str],
    has_quat: bool,
    data: NDArray[np.float64],
    origin: NDArray[np.float64],
) -> Trajectory:
    """The trajectory of a CSV's (M, len(header)) numbers."""

    def col(name: str) -> NDArray[np.float64]:
        return data[:, header.index(name)] if name in header else np.zeros(data.shape[0])

    t = col("time")
    xyz = np.column_stack([col("x") - origin[0], col("y") - origin[1], col("z") - origin[2]])
    if has_quat:
        # a file with both: the quaternion is the full attitude, the Euler columns may be rounded
        quat = np.column_stack([col(q) for q in QUATERNION])
        return _build(path, t, xyz, quat=quat)
    rpy = np.column_stack([col("roll"), col("pitch"), col("yaw")])
    return _build(path, t, xyz, rpy=rpy)


def _build(
    path: Path,
    t: NDArray[np.float64],
    xyz: NDArray[np.float64],
    rpy: NDArray[np.float64] | None = None,
    quat: NDArray[np.float64] | None = None,
) -> Trajectory:
    if t.shape[0] < 2:
        raise InputError(path, "needs at least two poses")
    values = [v for v in (t, xyz, rpy if rpy is not None else quat) if v is not None]
    if not all(np.all(np.isfinite(v)) for v in values):
        raise InputError(path, "holds NaN or inf")
    dt = np.diff(t)
    if np.any(dt == 0):
        i = int(np.argmax(dt == 0))
        raise InputError(path, f"duplicated time {num(t[i + 1])} (at pose {i + 2})")
    if np.any(dt < 0):
        raise InputError(path, f"time is not increasing (at pose {int(np.argmax(dt < 0)) + 2})")
    if quat is not None:
        norm = np.linalg.norm(quat, axis=1)
        if np.any(norm < 1e-9):
            k = int(np.argmax(norm < 1e-9))
            raise InputError(path, f"quaternion of pose {k + 1} (time {num(t[k])}) is zero")
        rpy = rpy_from_quaternions(quat / norm[:, None])
    assert rpy is not None
    return Trajectory(
        time=np.ascontiguousarray(t, dtype=np.float64),
        xyz=np.ascontiguousarray(xyz),
        rpy=np.ascontiguousarray(rpy),
    )


def write_trajectory(
    path: str | Path, traj: Trajectory, origin: NDArray[np.float64], overwrite: bool = True
) -> None:
    """Write a trajectory as the contract's Euler CSV (positions ``origin + xyz``, full float64
    precision), atomically."""
    path = Path(path)
    out = np.column_stack([traj.time, traj.xyz + origin, traj.rpy])
    with atomic_path(path, overwrite=overwrite) as tmp:
        np.savetxt(tmp, out, delimiter=",", header=",".join(COLUMNS), comments="", fmt="%.17g")


def write_tum(
    path: str | Path, traj: Trajectory, origin: NDArray[np.float64], overwrite: bool = True
) -> None:
    """Write a trajectory as a TUM file (``timestamp tx ty tz qx qy qz qw``), atomically."""
    path = Path(path)
    out = np.column_stack([traj.time, traj.xyz + origin, quaternions_from_rpy(traj.rpy)])
    with atomic_path(path, overwrite=overwrite) as tmp:
        np.savetxt(
            tmp,
            out,
            delimiter=" ",
            header="timestamp tx ty tz qx qy qz qw",
            comments="# ",
            fmt="%.17g",
        )
