"""Trajectory CSV: header ``time,x,y,z,roll,pitch,yaw`` (yaw radians, CCW from +x)."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from treeloc.errors import InputError
from treeloc.io.atomic import atomic_path
from treeloc.io.validate import num, number_table_error
from treeloc.survey import Trajectory

COLUMNS = ("time", "x", "y", "z", "roll", "pitch", "yaw")


def read_trajectory(path: str | Path, origin: NDArray[np.float64]) -> Trajectory:
    """Read and validate a trajectory; positions are returned relative to ``origin``."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "is a folder, not a file" if path.is_dir() else "no such file")
    with path.open("r", encoding="utf-8", errors="replace") as fh:
        header_line = fh.readline()
    if not header_line.strip():
        raise InputError(path, "is empty")
    header = [h.strip().lower() for h in header_line.strip().split(",")]
    missing = [c for c in COLUMNS if c not in header]
    if missing:
        raise InputError(path, f"missing column(s) {', '.join(missing)} (need {','.join(COLUMNS)})")
    try:
        with warnings.catch_warnings():  # a header alone is "no poses", said below
            warnings.simplefilter("ignore", UserWarning)
            data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2, dtype=np.float64)
    except ValueError:  # numpy's wording is about its own arguments: find the line
        raise number_table_error(path, len(header)) from None
    if data.shape[0] < 2:
        raise InputError(path, "needs at least two poses")
    if data.shape[1] != len(header):
        raise InputError(path, f"rows have {data.shape[1]} fields, header has {len(header)}")
    cols = {name: data[:, header.index(name)] for name in COLUMNS}
    if not all(np.all(np.isfinite(v)) for v in cols.values()):
        raise InputError(path, "holds NaN or inf")
    t = cols["time"]
    dt = np.diff(t)
    # line numbers count the header as line 1
    if np.any(dt == 0):
        i = int(np.argmax(dt == 0))
        raise InputError(path, f"duplicated time {num(t[i + 1])} at line {i + 3}")
    if np.any(dt < 0):
        raise InputError(path, f"time is not increasing at line {int(np.argmax(dt < 0)) + 3}")
    xyz = np.column_stack([cols["x"] - origin[0], cols["y"] - origin[1], cols["z"] - origin[2]])
    rpy = np.column_stack([cols["roll"], cols["pitch"], cols["yaw"]])
    return Trajectory(time=t.copy(), xyz=xyz, rpy=rpy)


def write_trajectory(path: str | Path, traj: Trajectory, origin: NDArray[np.float64]) -> None:
    """Write a trajectory CSV (positions ``origin + xyz``, full float64 precision), atomically."""
    path = Path(path)
    out = np.column_stack([traj.time, traj.xyz + origin, traj.rpy])
    with atomic_path(path, overwrite=True) as tmp:
        np.savetxt(tmp, out, delimiter=",", header=",".join(COLUMNS), comments="", fmt="%.17g")
