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
    CROWDED = "crowded"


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
    BRANCH = 5


class TreeKind(StrEnum):
    NORMAL = "normal"
    SMALL = "small"
    MISSING = "missing"


class TreeModelName(StrEnum):
    """How the simulator draws a tree (``OrchardConfig.tree_model``, ``--trees``)."""

    SIMPLE = "simple"
    INDIVIDUAL = "individual"


class OrchardConfig(BaseModel):
    """The orchard block: lines, trees, terrain, weeds and clutter (all lengths in metres).

    ``tree_model``: ``simple`` (the default, every number of the README was made with it) draws
    a crown as a few foliage clumps fitted to its width and height (``clumps``) on one trunk;
    ``individual`` makes each tree an individual (see
    :func:`treeloc.simulate.orchard.normal_tree`, the fields from ``vigour_fraction`` on): a
    trunk forking into scaffold leaders, each ending in a sub-crown of foliage clumps; leaning,
    forked and dead leaders; topping and side cuts; hedged lines; low branches hiding the trunk;
    leaf density varying between trees; and a smooth vigour field along each line (soil) shared
    by neighbours. The mapping pipeline does not yet hold on ``individual`` trees (issue 14
    item 5: trunk positions and recall drop).
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    tree_model: TreeModelName = TreeModelName.SIMPLE

    n_lines: int = Field(8, ge=2)
    n_positions: int = Field(56, ge=3)
    line_spacing_m: tuple[float, float] = (6.5, 7.5)
    tree_spacing_m: tuple[float, float] = (5.0, 6.5)
    along_jitter_m: float = 0.25
    across_jitter_m: float = 0.12
    missing_fraction: float = 0.03
    small_fraction: float = 0.04
    #: gaps kept on the line later-day surveys scan, where ``--changes`` plants young trees
    #: (``individual`` trees only: ``simple`` orchards stay as they were, ``--changes`` plants
    #: in their own gaps)
    replant_gaps: int = Field(3, ge=0)
    height_m: tuple[float, float] = (3.5, 7.5)
    height_mean_m: float = 5.5
    height_sd_m: float = 0.8
    width_m: tuple[float, float] = (3.5, 6.5)
    #: mean crown width / tree spacing: neighbours often touch (``individual``: 1.02, see
    #: :func:`default_orchard_config`)
    width_over_spacing: float = 0.98
    width_sd_m: float = 0.6
    depth_over_width: tuple[float, float] = (0.75, 0.95)
    #: foliage clumps of a ``simple`` crown
    clumps: tuple[int, int] = (5, 9)
    #: share of the height and width variance that is a smooth field along each line
    vigour_fraction: float = Field(0.4, ge=0.0, le=1.0)
    vigour_wavelength_m: tuple[float, float] = (40.0, 200.0)
    #: every this many positions of a line a pollinizer cultivar of upright habit (0: none)
    pollinizer_period: int = Field(3, ge=0)
    upright_tilt_deg: tuple[float, float] = (8.0, 25.0)
    #: younger trees (replanted a few years before) among the grown ones, 0.6-0.85 of the size
    young_fraction: float = Field(0.08, ge=0.0, le=1.0)
    #: scaffold leaders per tree, and height of the fork above ground
    leaders: tuple[int, int] = (2, 5)
    fork_height_m: tuple[float, float] = (0.55, 1.2)
    leader_tilt_deg: tuple[float, float] = (20.0, 50.0)
    #: leader length relative to the longest one of its tree (the tips' heights differ)
    leader_length: tuple[float, float] = (0.45, 1.0)
    forked_leader_fraction: float = Field(0.3, ge=0.0, le=1.0)
    #: the sub-crown at a leader's tip: radius / crown width, half height / crown height
    subcrown_radius: tuple[float, float] = (0.2, 0.3)
    subcrown_height: tuple[float, float] = (0.18, 0.3)
    clumps_per_leader: tuple[int, int] = (3, 5)
    #: water sprouts (thin shoots above the crown) per tree, Poisson mean
    sprouts_per_tree: float = Field(2.0, ge=0.0)
    #: crown lean: |N(0, sd)| for most trees, a strong lean for a few (over the neighbour)
    lean_sd_deg: float = Field(5.0, ge=0.0)
    strong_lean_fraction: float = Field(0.08, ge=0.0, le=1.0)
    strong_lean_deg: tuple[float, float] = (12.0, 25.0)
    #: the trunk leans by this fraction of the crown's lean
    trunk_lean_fraction: float = Field(0.4, ge=0.0, le=1.0)
    #: a dead or broken leader: its sub-crown is gone (a gap in the crown)
    dead_limb_fraction: float = Field(0.25, ge=0.0, le=1.0)
    clump_dropout: float = Field(0.08, ge=0.0, lt=1.0)
    #: topping cut at this fraction of the tree's height
    topped_fraction: float = Field(0.2, ge=0.0, le=1.0)
    topping_height: tuple[float, float] = (0.8, 0.95)
    #: a vertical cut across the row on one side of the crown (kept off the neighbour)
    side_cut_fraction: float = Field(0.15, ge=0.0, le=1.0)
    #: lines hedged on both alley faces, at this fraction of the half depth
    hedged_line_fraction: float = Field(0.4, ge=0.0, le=1.0)
    hedge_depth: tuple[float, float] = (0.75, 0.9)
    #: low branches near the trunk (they hide it from the scanner)
    low_canopy_fraction: float = Field(0.2, ge=0.0, le=1.0)
    #: log-normal spread of a tree's leaf density (multiplies the clumps' extinction)
    density_sd: float = Field(0.3, ge=0.0)
    #: the crown's ends along its line are sparser: extinction falls by up to this fraction
    end_thinning: float = Field(0.6, ge=0.0, lt=1.0)
    foliage_extinction_per_m: tuple[float, float] = (0.9, 1.8)
    slope: tuple[float, float] = (0.01, 0.03)
    undulation_amplitude_m: tuple[float, float] = (0.08, 0.3)
    undulation_wavelength_m: tuple[float, float] = (25.0, 90.0)
    weeds_per_m2: float = 0.12
    bearing_deg: tuple[float, float] = (0.0, 360.0)
    #: lines bent into concentric arcs of this radius at the first line (m; sign: + bends
    #: towards increasing line index); None = straight lines
    curve_radius_m: float | None = None

    @field_validator("curve_radius_m")
    @classmethod
    def _radius(cls, v: float | None) -> float | None:
        if v is not None and abs(v) < 50.0:
            raise ValueError(f"curve radius must be at least 50 m in magnitude, not {v}")
        return v


#: rolling terrain (``--terrain rolling``): long gentle hills of 1-2 m
ROLLING_TERRAIN = {"undulation_amplitude_m": (1.0, 2.0), "undulation_wavelength_m": (70.0, 160.0)}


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


def default_orchard_config(
    scenario: Scenario, small: bool, trees: TreeModelName | str = TreeModelName.SIMPLE
) -> OrchardConfig:
    """Orchard settings of a scenario.

    ``dense`` is a harder orchard (wider crowns, more gaps and replants, steeper slope);
    ``crowded`` packs the crowns so that nearly all neighbours touch (~89 %) with ~8 % small
    trees (replants and stunted trees) between them; ``small`` is a tiny orchard. ``trees``
    chooses the tree model (:class:`OrchardConfig`); ``individual`` crowns are less full than
    their fitted extent, so they are drawn a little wider.
    """
    individual = TreeModelName(trees) is TreeModelName.INDIVIDUAL
    kw: dict[str, object] = {"tree_model": TreeModelName(trees)}
    if individual:
        kw.update(width_over_spacing=1.02)
    if small:
        kw.update(n_lines=4, n_positions=10, replant_gaps=2)
    if scenario is Scenario.DENSE:
        kw.update(
            width_over_spacing=1.17 if individual else 1.1,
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
    if scenario is Scenario.CROWDED:
        kw.update(
            width_over_spacing=1.2,
            width_sd_m=0.45,
            width_m=(4.0, 7.5),
            tree_spacing_m=(4.8, 5.6),
            missing_fraction=0.02,
            small_fraction=0.08,
        )
    return OrchardConfig(**kw)


def default_rate_hz(small: bool) -> float:
    """Default scan rate: 20 Hz (full) or 6 Hz (``--small``, to keep tests fast)."""
    return 6.0 if small else 20.0
