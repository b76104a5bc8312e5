"""Ground model of a row pass and height above ground.

Real orchard terrain slopes along and across a row, so heights are taken above a ground
surface fitted to each pass, not above one level for the whole survey. The ground is
a grid over (along-row ``s``, ``lateral``) holding the lowest return per cell.
Cells whose lowest return sits well above their neighbourhood (only canopy or trunk was hit
there) are dropped and filled from the nearest ground cells, then the surface is smoothed.
Heights are the point's z minus the bilinear ground at its (s, lateral).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from treeloc.config import GroundConfig


@dataclass(frozen=True)
class GroundModel:
    """Ground height on a regular (s, lateral) grid.

    Attributes
    ----------
    s0, l0 : grid origin, metres.
    cell_m : cell edge, metres.
    z : (Ns, Nl) float64 ground height (same vertical datum as the points).
    """

    s0: float
    l0: float
    cell_m: float
    z: NDArray[np.float64]

    def height_at(
        self, s: NDArray[np.float64], lateral: NDArray[np.float64]
    ) -> NDArray[np.float64]:
        """Bilinear ground height at (s, lateral); clamped at the grid's edges. Shape (N,).

        The numbers of ``scipy.ndimage.map_coordinates(order=1, mode="nearest")`` on the cell
        coordinates, from a numba kernel (about 5x faster on a pass's points).
        """
        from treeloc._ground_kernels import bilinear_grid

        return np.asarray(
            bilinear_grid(
                np.ascontiguousarray(self.z, dtype=np.float64),
                float(self.s0),
                float(self.l0),
                float(self.cell_m),
                np.ascontiguousarray(s, dtype=np.float64),
                np.ascontiguousarray(lateral, dtype=np.float64),
            ),
            dtype=np.float64,
        )


def fit_ground(
    s: NDArray[np.float64], lateral: NDArray[np.float64], z: NDArray[np.float64], cfg: GroundConfig
) -> GroundModel:
    """Fit the ground of one pass from its points.

    Parameters
    ----------
    s, lateral, z : (N,) float64 point coordinates, metres.
    cfg : grid settings.
    """
    from treeloc._ground_kernels import lowest_per_cell

    c = cfg.cell_m
    s0, l0 = float(np.floor(s.min())), float(np.floor(lateral.min()))
    low = lowest_per_cell(
        np.ascontiguousarray(s, dtype=np.float64),
        np.ascontiguousarray(lateral, dtype=np.float64),
        np.ascontiguousarray(z, dtype=np.float64),
        s0,
        l0,
        float(c),
    )
    valid = np.isfinite(low)
    if not valid.any():
        return GroundModel(s0, l0, c, np.zeros(low.shape))
    for _ in range(2):
        filled = _fill_nearest(low, valid)
        med = median_filter_nearest(filled, cfg.neighbourhood_cells)
        valid &= low - med < cfg.max_step_m
    surface = _fill_nearest(low, valid)
    if cfg.smoothing_cells > 0:
        surface = ndimage.gaussian_filter(surface, cfg.smoothing_cells, mode="nearest")
    return GroundModel(s0, l0, c, surface)


def median_filter_nearest(z: NDArray[np.float64], size: int) -> NDArray[np.float64]:
    """``scipy.ndimage.median_filter(z, size=size, mode="nearest")`` of a 2-D grid without
    NaN: the same numbers (a median is one of the window's values), by one vectorised
    partition of every cell's window (~2.5x faster than ndimage's rank filter per cell on a
    pass's grid)."""
    from numpy.lib.stride_tricks import sliding_window_view

    size = int(size)
    half = size // 2
    padded = np.pad(z, ((half, size - 1 - half), (half, size - 1 - half)), mode="edge")
    windows = sliding_window_view(padded, (size, size)).reshape(z.shape[0], z.shape[1], -1)
    rank = size * size // 2
    return np.asarray(np.partition(windows, rank, axis=-1)[..., rank], dtype=np.float64)


def _fill_nearest(values: NDArray[np.float64], valid: NDArray[np.bool_]) -> NDArray[np.float64]:
    """Replace invalid cells by the value of the nearest valid cell."""
    if valid.all():
        return values.copy()
    idx = ndimage.distance_transform_edt(~valid, return_distances=False, return_indices=True)
    return np.asarray(values[tuple(idx)], dtype=np.float64)


def height_above_ground(
    s: NDArray[np.float64], lateral: NDArray[np.float64], z: NDArray[np.float64], cfg: GroundConfig
) -> tuple[NDArray[np.float64], GroundModel]:
    """Height of every point above the pass's ground model; returns (height (N,), model)."""
    model = fit_ground(s, lateral, z, cfg)
    return z - model.height_at(s, lateral), model
