"""Typed, frozen settings of the orchard simulator: orchard, vehicle, sensor, scenario."""

from __future__ import annotations

from enum import Enum, StrEnum

from pydantic import BaseModel, ConfigDict, Field, field_validator

MAX_RATE_HZ = 75.0
ANGULAR_RESOLUTIONS_DEG = (0.5, 1.0)


class Scenario(StrEnum):
    """What survey to simulate (see :mod:`treeloc.simulate.scenarios` for the layouts)."""

    MAP = "map"
    REPEAT = "repeat"
    REVERSE = "reverse"
    KIDNAP = "kidnap"
    DENSE = "dense"
    STOPREVERSE = "stopreverse"


class Gear(StrEnum):
    FORWARD = "forward"
    REVERSE = "reverse"


class SensorSide(StrEnum):
    """Side of the vehicle the LiDAR looks to."""

    RIGHT = "right"
    LEFT = "left"


class Surface(int, Enum):
    """Per-point surface code written to ``truth/labels.npz``."""

    GROUND = 0
    TRUNK = 1
    CANOPY = 2
    WEED = 3
    CLUTTER = 4


class TreeKind(StrEnum):
    NORMAL = "normal"
    SMALL = "small"
    MISSING = "missing"


class OrchardConfig(BaseModel):
    """The orchard block: lines, trees, terrain, weeds and clutter (all lengths in metres)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    n_lines: int = Field(8, ge=2)
    n_positions: int = Field(56, ge=3)
    line_spacing_m: tuple[float, float] = (6.5, 7.5)
    tree_spacing_m: tuple[float, float] = (5.0, 6.5)
    along_jitter_m: float = 0.25
    across_jitter_m: float = 0.12
    missing_fraction: float = 0.03
    small_fraction: float = 0.04
    height_m: tuple[float, float] = (3.5, 7.5)
    height_mean_m: float = 5.5
    height_sd_m: float = 0.8
    width_m: tuple[float, float] = (3.5, 6.5)
    width_over_spacing: float = 0.98  # mean crown width / tree spacing: neighbours often touch
    width_sd_m: float = 0.6
    depth_over_width: tuple[float, float] = (0.75, 0.95)
    clumps: tuple[int, int] = (5, 9)
    foliage_extinction_per_m: tuple[float, float] = (0.9, 1.8)
    slope: tuple[float, float] = (0.01, 0.03)
    undulation_amplitude_m: tuple[float, float] = (0.08, 0.3)
    weeds_per_m2: float = 0.12
    bearing_deg: tuple[float, float] = (0.0, 360.0)


class VehicleConfig(BaseModel):
    """Vehicle motion along the alleys and through the headland turns."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    speed_m_s: tuple[float, float] = (0.5, 2.0)
    turn_speed_m_s: float = 0.8
    reverse_speed_m_s: float = 1.0
    lateral_wobble_m: float = 0.12
    yaw_wobble_deg: float = 0.4
    vibration_deg: float = 0.25
    trajectory_rate_hz: float = Field(50.0, ge=10.0, le=200.0)
    headland_m: float = 7.0


class SensorConfig(BaseModel):
    """A vertical 2D LiDAR looking to the vehicle's right or left (LMS-291-like)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    rate_hz: float = Field(20.0, gt=0.0)
    angular_resolution_deg: float = 1.0
    fov_deg: float = 180.0
    range_noise_m: float = Field(0.02, ge=0.0)
    max_range_m: float = Field(30.0, gt=0.0)
    mount_height_m: float = 1.0
    mirror_rev_hz: float = 75.0
    side: SensorSide = SensorSide.RIGHT

    @field_validator("rate_hz")
    @classmethod
    def _rate(cls, v: float) -> float:
        if v > MAX_RATE_HZ:
            raise ValueError(f"scan rate {v} Hz exceeds the sensor's {MAX_RATE_HZ} Hz")
        return v

    @field_validator("angular_resolution_deg")
    @classmethod
    def _res(cls, v: float) -> float:
        if v not in ANGULAR_RESOLUTIONS_DEG:
            raise ValueError(f"angular resolution must be 0.5 or 1 degree, not {v}")
        return v


def default_orchard_config(scenario: Scenario, small: bool) -> OrchardConfig:
    """Orchard settings of a scenario: ``dense`` is a harder orchard; ``small`` a tiny one."""
    kw: dict[str, object] = {}
    if small:
        kw.update(n_lines=4, n_positions=10)
    if scenario is Scenario.DENSE:
        kw.update(
            width_over_spacing=1.1,
            width_sd_m=0.5,
            width_m=(4.5, 7.0),
            tree_spacing_m=(5.0, 5.6),
            missing_fraction=0.06,
            small_fraction=0.09,
            slope=(0.04, 0.07),
            undulation_amplitude_m=(0.2, 0.45),
            depth_over_width=(0.85, 1.0),
            weeds_per_m2=0.2,
        )
    return OrchardConfig(**kw)


def default_rate_hz(small: bool) -> float:
    """Default scan rate: 20 Hz (full) or 6 Hz (``--small``, to keep tests fast)."""
    return 6.0 if small else 20.0
