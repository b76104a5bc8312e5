"""In-memory survey: points with GPS time and the vehicle trajectory (paper section 4).

Coordinates are kept as float64 *relative to* ``origin`` so that float32 arithmetic later in the
pipeline never sees UTM-sized numbers; ``origin + xyz`` gives the survey-frame coordinates back.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class Trajectory:
    """Vehicle pose over time.

    Attributes
    ----------
    time : (M,) float64, seconds, strictly increasing (same clock as the points' GPS time).
    xyz : (M, 3) float64, metres, relative to the survey origin.
    rpy : (M, 3) float64, roll, pitch, yaw in radians (yaw counter-clockwise from +x).
    """

    time: NDArray[np.float64]
    xyz: NDArray[np.float64]
    rpy: NDArray[np.float64]

    @property
    def yaw(self) -> NDArray[np.float64]:
        return self.rpy[:, 2]

    def __len__(self) -> int:
        return int(self.time.shape[0])


@dataclass(frozen=True)
class Survey:
    """One survey: a point cloud and the trajectory that swept it.

    Attributes
    ----------
    xyz : (N, 3) float64, metres, relative to ``origin``.
    gps_time : (N,) float64, seconds.
    trajectory : the vehicle's poses, relative to the same ``origin``.
    origin : (3,) float64, the offset removed from every coordinate (survey frame).
    sensor_side : +1 if the LiDAR looks to the vehicle's right, -1 for left.
    sources : names of the files it was read from (for the map's metadata).
    """

    xyz: NDArray[np.float64]
    gps_time: NDArray[np.float64]
    trajectory: Trajectory
    origin: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))
    sensor_side: int = 1
    sources: tuple[str, ...] = ()

    def __len__(self) -> int:
        return int(self.gps_time.shape[0])
