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
        """Bilinear ground height at (s, lateral); clamped at the grid's edges. Shape (N,)."""
        fi = np.clip((s - self.s0) / self.cell_m - 0.5, 0, self.z.shape[0] - 1)
        fj = np.clip((lateral - self.l0) / self.cell_m - 0.5, 0, self.z.shape[1] - 1)
        return np.asarray(
            ndimage.map_coordinates(self.z, np.vstack([fi, fj]), order=1, mode="nearest"),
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
    c = cfg.cell_m
    s0, l0 = float(np.floor(s.min())), float(np.floor(lateral.min()))
    i = ((s - s0) / c).astype(np.int64)
    j = ((lateral - l0) / c).astype(np.int64)
    shape = (int(i.max()) + 1, int(j.max()) + 1)
    flat = i * shape[1] + j
    low = np.full(shape[0] * shape[1], np.inf)
    np.minimum.at(low, flat, z)
    low = low.reshape(shape)
    valid = np.isfinite(low)
    if not valid.any():
        return GroundModel(s0, l0, c, np.zeros(shape))
    for _ in range(2):
        filled = _fill_nearest(low, valid)
        med = ndimage.median_filter(filled, size=cfg.neighbourhood_cells, mode="nearest")
        valid &= low - med < cfg.max_step_m
    surface = _fill_nearest(low, valid)
    if cfg.smoothing_cells > 0:
        surface = ndimage.gaussian_filter(surface, cfg.smoothing_cells, mode="nearest")
    return GroundModel(s0, l0, c, surface)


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
