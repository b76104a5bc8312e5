"""Numba kernels of the ground stage (:mod:`treeloc.ground`): the per-point work of a pass.

Imported lazily by :mod:`treeloc.ground`, so that importing it (and loading a config) does not
import numba. Each kernel gives the numbers of the numpy / scipy.ndimage code it replaces (the
same operations in the same order), in one pass over the points and without temporaries.
"""

from __future__ import annotations

import numba as nb
import numpy as np


@nb.njit(cache=True, nogil=True)
def lowest_per_cell(s, lateral, z, s0, l0, cell):  # type: ignore[no-untyped-def]
    """(Ns, Nl) lowest ``z`` per grid cell (inf where no point), cell ``(i, j)`` holding the
    points with ``int((s - s0) / cell) == i`` and ``int((lateral - l0) / cell) == j``; the grid
    ends at the largest indices (``s0``, ``l0`` at or below the smallest coordinates).

    One pass over the points for the grid's extent (the largest coordinates: the index is
    monotone in them) and one for the minima, with no per-point temporaries."""
    n = s.shape[0]
    s_max = -np.inf
    l_max = -np.inf
    for k in range(n):
        s_max = max(s_max, s[k])
        l_max = max(l_max, lateral[k])
    ni = int((s_max - s0) / cell) + 1 if n else 0
    nj = int((l_max - l0) / cell) + 1 if n else 0
    low = np.full((ni, nj), np.inf)
    for k in range(n):
        i = int((s[k] - s0) / cell)
        j = int((lateral[k] - l0) / cell)
        if z[k] < low[i, j]:
            low[i, j] = z[k]
    return low


@nb.njit(cache=True, nogil=True)
def bilinear_grid(z, s0, l0, cell, s, lateral):  # type: ignore[no-untyped-def]
    """Bilinear value of the (Ns, Nl) cell-centred grid ``z`` at each (s, lateral), clamped at
    the edges: ``scipy.ndimage.map_coordinates(z, ..., order=1, mode="nearest")`` on the cell
    coordinates, with its weights and its order of sums."""
    n = s.shape[0]
    ni = z.shape[0]
    nj = z.shape[1]
    out = np.empty(n)
    for k in range(n):
        fi = min(max((s[k] - s0) / cell - 0.5, 0.0), ni - 1.0)
        fj = min(max((lateral[k] - l0) / cell - 0.5, 0.0), nj - 1.0)
        i0 = int(np.floor(fi))
        j0 = int(np.floor(fj))
        wi0 = 1.0 - (fi - i0)
        wj0 = 1.0 - (fj - j0)
        wi1 = 1.0 - wi0
        wj1 = 1.0 - wj0
        i1 = min(i0 + 1, ni - 1)
        j1 = min(j0 + 1, nj - 1)
        acc = z[i0, j0] * wi0 * wj0
        acc += z[i0, j1] * wi0 * wj1
        acc += z[i1, j0] * wi1 * wj0
        acc += z[i1, j1] * wi1 * wj1
        out[k] = acc
    return out
