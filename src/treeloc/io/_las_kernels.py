"""Numba kernel of the LAS/LAZ chunk reader (:class:`treeloc.io.las.LasChunks`).

Imported lazily, so that importing :mod:`treeloc.io.las` (e.g. to write a LAZ) needs no numba.
"""

from __future__ import annotations

import numba as nb
import numpy as np


@nb.njit(cache=True)
def scaled_coordinates(x_raw, y_raw, z_raw, scales, shift, xyz):  # type: ignore[no-untyped-def]
    """``(lo (3,), hi (3,))``: writes ``raw * scales[k] + shift[k]`` per axis in float64 into
    ``xyz`` (n, 3) (the numbers of :func:`treeloc.io.las._coordinates` with
    ``shift = offsets - origin``) and gives their per-axis min and max, in one pass over the
    (strided) LAS integer columns."""
    n = x_raw.shape[0]
    # the running bounds in scalars (registers), not in the arrays returned
    lo_x = lo_y = lo_z = np.inf
    hi_x = hi_y = hi_z = -np.inf
    for i in range(n):
        x = x_raw[i] * scales[0] + shift[0]
        y = y_raw[i] * scales[1] + shift[1]
        z = z_raw[i] * scales[2] + shift[2]
        xyz[i, 0] = x
        xyz[i, 1] = y
        xyz[i, 2] = z
        lo_x = min(lo_x, x)
        hi_x = max(hi_x, x)
        lo_y = min(lo_y, y)
        hi_y = max(hi_y, y)
        lo_z = min(lo_z, z)
        hi_z = max(hi_z, z)
    return np.array([lo_x, lo_y, lo_z]), np.array([hi_x, hi_y, hi_z])
