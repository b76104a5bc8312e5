"""Every tunable number of treeloc, one typed, frozen model per stage, nested in
:class:`TreelocConfig`.

This module is a leaf: it imports nothing of the pipeline (loading or printing a config costs no
numba import). Units are in the field names (``slice_width_m``, ``gap_min_m``); every field has
a description (``treeloc config show`` prints them with the defaults). Validation happens once,
at load: a bad value or a bad combination is a one-line :class:`~treeloc.errors.InputError`
before any data is read. The resolved config is saved in every map and beside every output
(``FILE.run.json``).
"""

from __future__ import annotations

import json
from enum import StrEnum
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    PositiveFloat,
    ValidationError,
    model_validator,
)

from treeloc.errors import InputError
from treeloc.options import Direction, Mode, MotionModel, Transitions

__all__ = [
    "CalibrationConfig",
    "DifferenceScale",
    "Direction",
    "DirectionModel",
    "Family",
    "GroundConfig",
    "InventoryConfig",
    "Likelihood",
    "LocaliserConfig",
    "Mode",
    "Model",
    "MotionModel",
    "NoiseModel",
    "PoseConfig",
    "RowConfig",
    "SegmentationConfig",
    "SelfCalibrationConfig",
    "SliceConfig",
    "TreeConfig",
    "TreelocConfig",
    "Transitions",
    "TrunkMethod",
    "load_config",
    "parse_override",
]


# --- Vocabularies of the commands (typed, shared by the library and the CLI) -----------------

# Mode, Direction, MotionModel, Transitions: in treeloc.options (the CLI parses with them
# before pydantic is imported); imported above.


# --- Stage configs ----------------------------------------------------------------------------


class RowConfig(BaseModel):
    """Row pass detection and the lateral band of the scanned line."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    heading_smoothing_s: float = Field(2.0, gt=0, description="window of the yaw-rate smoother")
    max_yaw_rate_rad_s: float = Field(0.06, gt=0, description="above this the vehicle is turning")
    max_heading_deviation_rad: float = Field(
        0.35,
        gt=0,
        description="straight stretches either side of a stop or a wobble are one pass only if "
        "their headings where they meet agree this closely",
    )
    min_bend_radius_m: float = Field(
        30.0,
        gt=0,
        description="a pass follows bends of larger radius (a curved row: 150 m and more); where "
        "the path bends tighter (a headland turn, 2-4 m, driven however slowly) the pass ends",
    )
    bend_window_m: float = Field(
        10.0, gt=0, description="travel (m) over which the heading change of a bend is measured"
    )
    min_speed_m_s: float = Field(0.05, ge=0, description="slower than this counts as standing")
    stop_min_s: float = Field(
        1.0,
        gt=0,
        description="standing this long is a stop: its points are dropped and the pass is split "
        "there unless the motion goes on the same way",
    )
    join_max_lateral_m: float = Field(
        1.0,
        gt=0,
        description="straight stretches either side of a stop or a wobble are one pass only if "
        "the path goes on within this distance sideways (else it changed alley mid-row)",
    )
    min_row_length_m: float = Field(8.0, gt=0, description="shorter straight stretches are dropped")
    path_smoothing_m: float = Field(4.0, gt=0, description="window of the path smoother")
    path_step_m: float = Field(0.25, gt=0, description="spacing of the resampled path")
    band_near_m: float = Field(0.6, ge=0, description="lateral start of the band (the vehicle)")
    band_far_factor: float = Field(
        1.9,
        gt=1,
        description="band ends at this times the line's lateral offset: past it, the next line",
    )
    line_offset_m: float | None = Field(
        None, gt=0, description="lateral offset of the scanned line; None: estimate from the data"
    )
    trunk_band_m: tuple[float, float] = Field(
        (0.15, 1.3),
        description="heights (m) whose hits locate the trunk line: trunks rise through all of "
        "it from the ground, low canopy fills only part of it",
    )
    canopy_band_m: tuple[float, float] = Field(
        (1.5, 4.0), description="fallback heights for the line offset where no trunk line is seen"
    )
    line_search_max_m: float = Field(
        15.0, gt=0, description="farthest lateral offset searched for the line"
    )
    line_bin_m: float = Field(0.1, gt=0, description="lateral step of the line search (m)")
    trunk_column_width_m: float = Field(
        0.2,
        gt=0,
        description="lateral width (m) of a column tested for a trunk (a trunk plus its lean "
        "over the band)",
    )
    trunk_column_length_m: float = Field(
        0.2, gt=0, description="along-row length (m) of a column tested for a trunk"
    )
    trunk_min_extent_m: float = Field(
        0.6,
        gt=0,
        description="a column holds a trunk if its hits rise without a gap over this height (m)",
    )
    trunk_max_gap_m: float = Field(
        0.15, gt=0, description="largest vertical gap (m) between successive hits on one trunk"
    )
    trunk_max_gap_per_m: float = Field(
        0.03,
        ge=0,
        description="the allowed gap grows by this (m per m of lateral range): beams spread",
    )
    trunk_max_width_m: float = Field(
        0.6,
        gt=0,
        description="along-row runs of trunk columns longer than this (m) are not a trunk "
        "(a skirt of branches, a hedge, a wall, an obstacle)",
    )
    line_peak_fraction: float = Field(
        0.5,
        gt=0,
        le=1,
        description="the nearest lateral peak of the trunk count holding this fraction of the "
        "strongest is the line (the next line, seen through gaps, is farther)",
    )
    line_min_trunks: int = Field(
        3, ge=1, description="fewer trunks at the best lateral: the canopy band stands in"
    )
    line_min_hits: int = Field(
        50, ge=1, description="hits the canopy band needs to locate the line"
    )
    default_line_offset_m: float = Field(3.5, gt=0, description="line offset when nothing is seen")


class GroundConfig(BaseModel):
    """Grid ground model."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    cell_m: float = Field(1.0, gt=0, description="grid cell edge (along-row and lateral)")
    neighbourhood_cells: int = Field(7, ge=3, description="median window for outlier cells")
    max_step_m: float = Field(
        0.3, gt=0, description="cells this far above the median are not ground"
    )
    smoothing_cells: float = Field(1.0, ge=0, description="Gaussian sigma of the final smoothing")


class SliceConfig(BaseModel):
    """Slicing and voxel parameters (paper 3.1).

    Attributes
    ----------
    slice_width_m : float
        Along-row width of a slice (paper: 0.2 m).
    voxel_edge_m : float
        Edge of the cubic voxels that measure volume (the paper does not say; 0.2 m).
    dma_broad_m : float
        Width of the broad moving-average window of volume (about half a tree: the local
        surroundings of a slice).
    dma_narrow_m : float
        Width of the narrow moving-average window of volume (a few slices: the immediate
        neighbourhood, wide enough to smooth single-slice noise).
    volume_min_height_m : float
        Points at or below this height above ground are ground returns: they count for the
        slice's point count and height, not for its volume (a ground stripe would otherwise add
        a constant to every slice).
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    slice_width_m: float = Field(0.2, gt=0)
    voxel_edge_m: float = Field(0.2, gt=0)
    dma_broad_m: float = Field(4.0, gt=0)
    dma_narrow_m: float = Field(0.6, gt=0)
    volume_min_height_m: float = Field(0.1, ge=0)
    max_fill_m: float = Field(
        1.0, ge=0, description="runs of unscanned slices up to this long are interpolated"
    )

    @model_validator(mode="after")
    def _windows_ordered(self) -> SliceConfig:
        if self.dma_narrow_m >= self.dma_broad_m:
            raise ValueError("dma_narrow_m must be smaller than dma_broad_m")
        return self


class Model(StrEnum):
    """Which segmentation model to run."""

    FOUR_STATE = "four_state"
    """The paper's orchard model: gap, tree, boundary, small tree; height, volume and dma."""
    WELLINGTON3 = "wellington3"
    """Baseline of Wellington et al. 2012: gap, tree, boundary; height only."""


class Family(StrEnum):
    """Distribution family of an observation likelihood."""

    GAUSSIAN = "gaussian"
    GAMMA = "gamma"
    """For a positive feature (volume): vanishes at 0, so an empty slice is no tree."""


class Likelihood(BaseModel):
    """An observation likelihood on one slice feature, given by its mean and standard
    deviation (units of that feature) and its family."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    mean: float
    std: float = Field(gt=0)
    family: Family = Family.GAUSSIAN

    @model_validator(mode="after")
    def _gamma_positive(self) -> Likelihood:
        if self.family is Family.GAMMA and self.mean <= 0:
            raise ValueError("a gamma likelihood needs a positive mean")
        return self

    def log_pdf(self, x: np.ndarray) -> np.ndarray:
        """Log density at ``x`` (any shape); ``-inf`` outside the support."""
        from scipy.special import gammaln

        x = np.asarray(x, dtype=np.float64)
        if self.family is Family.GAUSSIAN:
            z = (x - self.mean) / self.std
            return -0.5 * z * z - np.log(self.std * np.sqrt(2.0 * np.pi))
        shape = (self.mean / self.std) ** 2
        scale = self.std**2 / self.mean
        with np.errstate(divide="ignore", invalid="ignore"):
            out = (shape - 1.0) * np.log(x) - x / scale - gammaln(shape) - shape * np.log(scale)
        return np.where(x > 0, out, -np.inf)

    def fitted(self, values: np.ndarray, min_std: float) -> Likelihood:
        """Maximum-likelihood refit of the same family to ``values`` (at least two)."""
        values = np.asarray(values, dtype=np.float64)
        if self.family is Family.GAUSSIAN:
            return self.model_copy(
                update={"mean": float(values.mean()), "std": max(float(values.std()), min_std)}
            )
        from scipy.stats import gamma as gamma_dist

        pos = values[values > 0]
        if pos.size < 2 or np.ptp(pos) == 0:
            return self
        shape, _, scale = gamma_dist.fit(pos, floc=0.0)
        mean = shape * scale
        return self.model_copy(
            update={"mean": float(mean), "std": max(float(np.sqrt(shape) * scale), min_std)}
        )


class SegmentationConfig(BaseModel):
    """Parameters of the orchard HSMM (paper 3.1), in physical units.

    Attributes
    ----------
    model : Model
        Four-state orchard model (paper) or the three-state height-only baseline.
    tree_width_mean_m, tree_width_std_m : float
        Gaussian tree-width duration (m). Between two touching crowns a segment spans about
        one planting spacing, which varies less than crown widths: a narrow std (0.7 m, was
        0.9 m) keeps boundaries from slipping by half a tree in crowded rows (CHANGELOG.md).
    max_tree_width_m : float
        Longest tree segment (m); longer canopies are split by a boundary.
    small_width_min_m, small_width_max_m : float
        Uniform small-tree width (m). The minimum (1.0 m, was 0.8 m) keeps the narrow notch
        between two crown edges a boundary when a small tree may touch a tree (below).
    gap_min_m, gap_max_m : float
        Uniform gap width (m); the minimum stops gap/small-tree flicker.
    p_gap_to_small : float
        Probability that a gap is followed by a small tree rather than a tree.
    p_tree_to_small_touching : float
        Probability that a tree is followed directly by a small tree, with no gap between
        them (a replant or a stunted tree under the edge of its neighbour's crown, as in
        crowded rows); the tree's other exits (boundary, gap) share the rest. A small tree is
        likewise followed directly by a tree with ``p_small_to_tree_touching`` (else by a
        gap). The paper's Fig. 3 is lost; both 0 is the gap-only reading (gap -> small ->
        gap). Defaults 0.002 and 0.3 (were 0): with ``trunk_evidence`` such a touching small
        tree must show its trunk (``touching_small_trunk_none_log_weight``), which keeps the
        low skirt of an individual tree beside a gap from being taken for one; without trunk
        evidence 8 such skirts appeared in 2683 trees of individual-tree orchards, so there
        set both to 0 for the paper's reading (README, crowded orchards).
    p_small_to_tree_touching : float
        Probability that a small tree is followed directly by a tree rather than by a gap.
    p_tree_to_boundary : float
        Probability that a tree is followed by a touching tree (through a boundary slice)
        rather than by a gap.
    gap_height_m, small_height_m : Likelihood
        Slice height likelihoods of gap and small tree (m). Defaults: weeds and ground give
        0-0.4 m; young replants are 1-2.5 m tall.
    tree_volume_m3 : Likelihood
        Slice volume likelihood of tree (m^3 per 0.2 m slice with 0.2 m voxels), a gamma
        (positive, vanishing at 0, so an empty slice is never tree-like). Default: a one-sided
        scan of a 3-7 m crown fills 20-35 voxel rows, 2-5 voxels deep (measured values: see
        CHANGELOG.md, Measurements).
    boundary_dma_m3 : Likelihood
        Gaussian likelihood of the difference of moving averages of volume at a boundary
        (m^3): where two crowns meet the volume is ~0.2-0.4 m^3 below its surroundings. The
        default mean lies above the maximum-likelihood fit to true boundary slices: a higher
        mean places each boundary at the deepest part of the dip, which places more trees
        within two slices of the truth (CHANGELOG.md, Measurements). Its std (0.12 m^3, was
        0.15) sharpens the choice between the faint dips of overlapping crowns.
    tree_height_m, boundary_height_m : Likelihood
        Height likelihoods of tree and boundary, used by ``Model.WELLINGTON3`` only (m).
    gap_clutter_fraction, clutter_max_height_m : float
        A gap slice may hold a thin object (an end post, a sprinkler riser, a tall weed): the
        gap height likelihood is the weed Gaussian mixed with this fraction of a uniform
        density over 0..``clutter_max_height_m``. A post one or two slices wide then costs a
        gap less than opening a small-tree segment around it; a real replant, several slices
        of canopy, still wins the small-tree state.
    log_likelihood_floor : float
        Lower bound of every per-slice observation log likelihood: a single outlying slice
        (a post or a tall weed in a gap, a ray through a crown) cannot veto a state.
    max_unscanned_m : float
        Runs of slices without any point up to this long (m) are taken as unscanned (the
        scanner moved more than a slice between two scans) and carry no evidence; longer runs
        without points are observations of emptiness (height 0, volume 0).
    censor_ends : bool
        Let the first and the last segment of the row be cut short.
    trunk_evidence : bool
        Ours (four-state model only; False is the paper's model): the trunks seen in the pass
        (hits rising through the trunk band near the line, :func:`treeloc.segment.trunk_positions`)
        weigh each tree segment: one trunk near its middle is expected. Where two crowns overlap
        so far that the volume shows no dip between them, their two trunks still mark two
        trees, and a boundary does not slip onto a trunk (README, crowded orchards).
    trunk_none_log_weight : float
        Log weight of a tree segment holding no trunk (the lowest canopy or weeds hide it). 0:
        a trunk seen is evidence, a trunk not seen is none (where no trunk is seen at all the
        segmentation is the paper's).
    small_trunk_none_log_weight : float
        The same for a small-tree segment (which, like a tree, expects one trunk near its
        middle).
    touching_small_trunk_none_log_weight : float
        The same for a small tree that touches a tree (no gap between them): with trunk
        evidence such a small tree is a state of its own that must show its trunk
        (:func:`treeloc.segment.touching_small_model`), so the low skirt of a tree is not taken
        for one.
    trunk_extra_log_weight : float
        Log weight of each trunk past the first in one tree segment (two trees merged).
    trunk_offset_std_m : float
        Standard deviation (m) of a single trunk's offset from its segment's middle (crowns
        are not symmetric about their trunk).
    trunk_offset_floor_log_weight : float
        Lowest log weight of that offset (a leaning crown far off its trunk costs at most this).
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    model: Model = Model.FOUR_STATE
    slice_width_m: float = Field(0.2, gt=0)
    tree_width_mean_m: float = Field(5.0, gt=0)
    tree_width_std_m: float = Field(0.7, gt=0)
    max_tree_width_m: float = Field(8.0, gt=0)
    small_width_min_m: float = Field(1.0, gt=0)
    small_width_max_m: float = Field(2.6, gt=0)
    gap_min_m: float = Field(0.6, gt=0)
    gap_max_m: float = Field(60.0, gt=0)
    p_gap_to_small: float = Field(0.15, gt=0, lt=1)
    p_tree_to_small_touching: float = Field(0.002, ge=0, lt=1)
    p_small_to_tree_touching: float = Field(0.3, ge=0, lt=1)
    p_tree_to_boundary: float = Field(0.7, gt=0, lt=1)
    gap_height_m: Likelihood = Likelihood(mean=0.15, std=0.25)
    small_height_m: Likelihood = Likelihood(mean=1.8, std=0.6)
    tree_volume_m3: Likelihood = Likelihood(mean=0.55, std=0.25, family=Family.GAMMA)
    boundary_dma_m3: Likelihood = Likelihood(mean=0.3, std=0.12)
    tree_height_m: Likelihood = Likelihood(mean=5.0, std=1.5)
    boundary_height_m: Likelihood = Likelihood(mean=3.0, std=1.2)
    log_likelihood_floor: float = -12.0
    gap_clutter_fraction: float = Field(0.03, ge=0, lt=1)
    clutter_max_height_m: float = Field(8.0, gt=0)
    max_unscanned_m: float = Field(0.6, ge=0)
    censor_ends: bool = True
    trunk_evidence: bool = True
    trunk_none_log_weight: float = Field(0.0, le=0)
    small_trunk_none_log_weight: float = Field(0.0, le=0)
    touching_small_trunk_none_log_weight: float = Field(-10.0, le=0)
    trunk_extra_log_weight: float = Field(-5.0, le=0)
    trunk_offset_std_m: float = Field(0.6, gt=0)
    trunk_offset_floor_log_weight: float = Field(-4.0, le=0)

    @model_validator(mode="after")
    def _ranges(self) -> SegmentationConfig:
        if self.small_width_min_m > self.small_width_max_m:
            raise ValueError("small_width_min_m must not exceed small_width_max_m")
        if self.gap_min_m > self.gap_max_m:
            raise ValueError("gap_min_m must not exceed gap_max_m")
        if self.max_tree_width_m < self.slice_width_m:
            raise ValueError("max_tree_width_m must be at least one slice")
        return self

    def slices(self, length_m: float) -> int:
        """A length in whole slices (at least 1)."""
        return max(1, int(round(length_m / self.slice_width_m)))


class TrunkMethod(StrEnum):
    """How a segment's trunk is found (``TreeConfig.trunk_method``; the paper is silent)."""

    #: the densest trunk-like column of hits near the pass's trunk line (ours, default)
    COLUMN = "column"
    #: the largest group of hits on rising columns (ours, the default until 2026-12-18)
    RISING = "rising"


class TreeConfig(BaseModel):
    """Per-tree characterisation (paper 3.2): the trunk estimate of each segment.

    ``trunk_method`` COLUMN: a trunk is a narrow column of hits that stands on the ground and
    fills the trunk band from bottom to top, at the lateral of the pass's other trunks. Each
    window of ``2 trunk_window_along_m`` x ``2 trunk_window_lateral_m`` (along-row x lateral,
    on a ``trunk_grid_m`` grid) over the segment's trunk-band hits is a candidate if its hits
    fill at least ``trunk_min_cover`` of the band's ``trunk_cover_bin_m`` height bins, include
    one below ``trunk_max_foot_m`` and number at least ``trunk_min_hits``. Low canopy and skirts
    hanging in front of a trunk leave hits scattered in height and depth, or not reaching the
    ground: they are not taken for the trunk. The pass's trunk line is the median lateral of
    the candidates found within ``trunk_lateral_m`` of the estimated line offset; a segment's
    trunk is its candidate with most hits within ``trunk_line_tolerance_m`` of that line (the
    near-face correction below applied), else, where the trunk is hidden, the segment's centre
    on the trunk line. ``trunk_method`` RISING: the earlier estimate (``trunk_rising_only``,
    ``trunk_split_m``).

    Attributes
    ----------
    trunk_band_m : (float, float)
        Heights above ground (m) of the hits that locate a trunk (above the weeds, below most
        crowns).
    trunk_lateral_m : float
        Hits farther than this from the scanned line (m) are not trunk hits.
    trunk_min_hits : int
        Fewer trunk hits (COLUMN: in a window): the trunk is put at the segment's centre.
    trunk_rising_only : bool
        RISING: locate a trunk only from hits on columns that rise like a trunk (``RowConfig``'s
        ``trunk_min_extent_m``: low branches in front of it do not), where there are
        ``trunk_min_hits`` such hits; else from all the trunk band's hits near the line.
    trunk_split_m : float
        RISING and the segmentation's trunk evidence (``segment.trunk_positions``): such hits
        farther apart along the row than this (m) belong to different trunks (a segment may
        hold two); the trunk with most hits is taken.
    trunk_near_face : bool
        Those hits are the sensor-facing half of a round trunk: its centre is put ``pi / 4``
        of the radius (half the hits' along-row extent) farther from the sensor than their
        mean (ours; without it trunks sit ~0.1-0.2 m towards the scanned side).
    trunk_max_radius_m : float
        Largest trunk radius (m) that correction assumes: a wider group of hits holds more
        than the trunk (a low branch, a lean).
    trunk_method : TrunkMethod
        COLUMN (default) or RISING (see above).
    trunk_window_along_m, trunk_window_lateral_m : float
        Half sizes (m) of a candidate trunk window, along the row and across it.
    trunk_grid_m : float
        Step (m) of the windows' centres, both ways.
    trunk_cover_bin_m : float
        Height bins (m) of the trunk band a trunk's hits must fill.
    trunk_min_cover : float
        Fraction of those bins a candidate's hits must fill.
    trunk_max_foot_m : float
        A candidate holds a hit below this height above ground (m): a trunk stands on it.
    trunk_line_tolerance_m : float
        A segment's trunk lies within this (m) of the pass's trunk line.
    trunk_off_line_min_hits_ratio : float
        ... unless no candidate does and its best one behind the line has at least this
        times the median hits of the pass's trunks on the line (a trunk planted off the line;
        in front of it low canopy hangs; 0: never).
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    trunk_band_m: tuple[float, float] = Field((0.15, 0.9))
    trunk_lateral_m: float = Field(1.0, gt=0)
    trunk_min_hits: int = Field(3, ge=1)
    trunk_rising_only: bool = Field(True)
    trunk_split_m: float = Field(0.4, gt=0)
    trunk_near_face: bool = Field(True)
    trunk_max_radius_m: float = Field(0.2, gt=0)
    trunk_method: TrunkMethod = TrunkMethod.COLUMN
    trunk_window_along_m: float = Field(0.2, gt=0)
    trunk_window_lateral_m: float = Field(0.1, gt=0)
    trunk_grid_m: float = Field(0.05, gt=0)
    trunk_cover_bin_m: float = Field(0.1, gt=0)
    trunk_min_cover: float = Field(0.75, ge=0, le=1)
    trunk_max_foot_m: float = Field(0.3, gt=0)
    trunk_line_tolerance_m: float = Field(0.45, gt=0)
    trunk_off_line_min_hits_ratio: float = Field(1.0, ge=0)


class DifferenceScale(StrEnum):
    """How the Eq. 2 difference is scaled before the likelihood lookup."""

    RAW = "raw"
    PER_SLICE = "per_slice"


class CalibrationConfig(BaseModel):
    """How a match likelihood table is built.

    Parameters
    ----------
    n_quantiles : int
        Table size M + 1 (quantile levels 0, 1/M, ..., 1).
    floor_relative : float
        Floor of L relative to L(0) = 1 (never rule a tree out).
    scale : DifferenceScale
        RAW (paper, default) or PER_SLICE (ours). Measured on synthetic maps (4 seeds,
        directed online / undirected offline correct ratio): equal at the paper's noise,
        RAW better at 2x noise (0.967 / 0.979 vs 0.964 / 0.929), so RAW is the default.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    n_quantiles: int = Field(256, ge=2, le=100_000)
    floor_relative: float = Field(1e-3, gt=0.0, le=1.0)
    scale: DifferenceScale = DifferenceScale.RAW


class NoiseModel(BaseModel):
    """The measured noise of the paper (Sec. 4.4), used to simulate same-tree differences.

    Parameters
    ----------
    height_noise_m : float
        Std of the per-slice height noise (0.25 m).
    boundary_noise_slices : float
        Std of each segment boundary, in slices (1.0).
    n_pairs : int
        Simulated pairs for the default table.
    seed : int
        Seed of the simulation (the default table is deterministic).
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    height_noise_m: float = Field(0.25, ge=0.0)
    boundary_noise_slices: float = Field(1.0, ge=0.0)
    n_pairs: int = Field(4000, ge=10)
    seed: int = 20140601


class DirectionModel(StrEnum):
    """How the direction of travel enters the model (module docstring)."""

    DIRECTED = "directed"
    UNDIRECTED = "undirected"
    MIRRORED = "mirrored"


class LocaliserConfig(BaseModel):
    """Map HMM parameters (paper 3.3).

    Parameters
    ----------
    p_self, p_next, p_skip : float
        Probabilities of staying on a tree (split), moving to the next one, skipping 2..K
        ahead (missed / merged trees); normalised to sum to 1.
    skip_decay : float
        Geometric ratio between successive skip lengths.
    max_skip : int
        K, the longest move in trees.
    p_turn : float
        MIRRORED only: probability of reversing direction at a step.
    likelihood_floor : float
        Emission floor (on top of the match likelihood's own floor).
    direction : DirectionModel
    prune_mass : float
        Online only: bound on each step's total-variation error from pruning (0 = exact
        filter): states whose predicted mass could hold at most this share of the posterior
        are not evaluated (:mod:`treeloc.hmm`).
    transitions : Transitions
        TURN (ours) or PAPER (uniform row-end spread).
    start_row_trust : float
        With a start row given: the prior probability that the vehicle starts in it; the rest is
        spread over every map tree, so a wrong start row cannot lock the filter out of the right
        one (in-pass steps never leave a row).
    turn_floor : float
        TURN: share of the mass at a turn spread evenly over every row entry, whatever the
        odometry says (wrong odometry or a kidnapped start cannot lock the filter out).
    turn_along_sigma_m, turn_lateral_sigma_m : float
        TURN: 1-sigma disagreement, along and across the last pass's heading, between the
        turn's odometry (from the last tree of a pass to the first of the next) and the map's
        tree positions.
    turn_heading_sigma_deg : float
        TURN: 1-sigma disagreement of the heading change.
    turn_cutoff_sigma : float
        TURN: map trees beyond this many sigmas get no odometry weight (only the floor).
    advance_sigma_m : float
        TURN, within a row pass: 1-sigma disagreement between the query's odometry from one
        observed trunk to the next (along the pass) and the map's distance between the two
        trees of a move (next, skip, stay); 0 turns the in-row odometry off.
    advance_floor : float
        TURN, within a row pass: the least weight a move keeps relative to the best-fitting one,
        whatever the odometry says (a trunk estimate metres off, a split or merged tree).
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    p_self: float = Field(0.05, ge=0.0, le=1.0)
    p_next: float = Field(0.85, ge=0.0, le=1.0)
    p_skip: float = Field(0.10, ge=0.0, le=1.0)
    skip_decay: float = Field(0.3, ge=0.0)
    max_skip: int = Field(4, ge=1, le=64)
    p_turn: float = Field(0.01, ge=0.0, le=1.0)
    likelihood_floor: float = Field(1e-3, gt=0.0, le=1.0)
    direction: DirectionModel = DirectionModel.DIRECTED
    prune_mass: float = Field(
        1e-6, ge=0.0, lt=1.0, description="online: bound on a step's pruning error (0: exact)"
    )
    transitions: Transitions = Field(
        Transitions.TURN, description="turn: odometry-weighted row entries; paper: even spread"
    )
    start_row_trust: float = Field(
        0.999, gt=0.0, le=1.0, description="prior probability that a given start row is right"
    )
    turn_floor: float = Field(
        1e-5, gt=0.0, le=1.0, description="share of a turn's mass spread evenly over every entry"
    )
    turn_along_sigma_m: float = Field(
        1.5, gt=0.0, description="odometry vs map disagreement along the last heading (1 sigma)"
    )
    turn_lateral_sigma_m: float = Field(
        1.0, gt=0.0, description="odometry vs map disagreement across the last heading (1 sigma)"
    )
    turn_heading_sigma_deg: float = Field(
        15.0, gt=0.0, description="odometry vs map disagreement of the heading change (1 sigma)"
    )
    turn_cutoff_sigma: float = Field(
        4.0, gt=0.0, description="map trees beyond this many sigmas get only the floor"
    )
    advance_sigma_m: float = Field(
        0.6,
        ge=0.0,
        description="in a row: odometry between two trunks vs the map's distance of a move "
        "(1 sigma; 0: off)",
    )
    advance_floor: float = Field(
        0.05, gt=0.0, le=1.0, description="in a row: least relative weight of a move"
    )


class SelfCalibrationConfig(BaseModel):
    """Self-calibration of the match likelihood from repeat surveys without truth (ours).

    Attributes
    ----------
    sequence_length : int
        Length of the exhaustive sequence matches taken as confident (Table 2: unambiguous at
        length >= 10).
    margin : float
        A window match is confident when the second-best match elsewhere costs at least this
        many times the best.
    smoother_min_probability : float
        Fallback (rows too short for sequences): smoothed matches at least this probable.
    smoother_iterations : int
        Localise-recalibrate rounds of the fallback.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    sequence_length: int = Field(10, ge=2)
    margin: float = Field(1.5, ge=1.0)
    smoother_min_probability: float = Field(0.99, gt=0.0, le=1.0)
    smoother_iterations: int = Field(2, ge=1)


class PoseConfig(BaseModel):
    """Platform pose in the map's frame from matched trees (ours; :mod:`treeloc.pose`).

    The query->map transform is a similarity that drifts slowly along the survey: a random walk
    per metre travelled (and per radian turned) between keyframes, corrected by matched trees.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    keyframe_spacing_m: float = Field(
        0.5, gt=0, description="distance travelled between keyframes of the drifting transform"
    )
    keyframe_turn_rad: float = Field(
        0.05, gt=0, description="heading change between keyframes (turning on the spot)"
    )
    tree_along_sigma_m: float = Field(
        0.18, gt=0, description="1-sigma along-row disagreement of a matched trunk pair"
    )
    tree_lateral_sigma_m: float = Field(
        0.05, gt=0, description="1-sigma across-row disagreement of a matched trunk pair"
    )
    estimate_tree_noise: bool = Field(
        True,
        description="offline: rescale the trunk noise to the survey's own residuals (robust)",
    )
    odometry_along_sigma_m_per_sqrt_m: float = Field(
        0.02, gt=0, description="random walk of the position along the travel, per metre travelled"
    )
    odometry_across_sigma_m_per_sqrt_m: float = Field(
        0.005,
        gt=0,
        description="random walk of the position across the travel, per metre travelled",
    )
    odometry_heading_sigma_rad_per_sqrt_m: float = Field(
        5e-4, gt=0, description="random walk of the transform's rotation per metre travelled"
    )
    odometry_turn_sigma_rad_per_sqrt_rad: float = Field(
        0.01, ge=0, description="random walk of the transform's rotation per radian turned"
    )
    odometry_scale_sigma_per_sqrt_m: float = Field(
        1e-4, ge=0, description="random walk of the log odometry scale per metre travelled"
    )
    odometry_turn_scale_sigma_per_sqrt_rad: float = Field(
        0.003, ge=0, description="random walk of the log odometry scale per radian turned"
    )
    scale_prior_sigma: float = Field(
        0.01, gt=0, description="prior 1-sigma of the log odometry scale (its relative error)"
    )
    process_noise_scales: tuple[PositiveFloat, ...] = Field(
        (0.125, 0.25, 0.5, 1.0, 2.0),
        min_length=1,
        description="online: the odometry random walks above scaled by each of these, one "
        "filter each, mixed by the likelihood of their innovations so far; (1.0,): one filter",
    )
    min_probability: float = Field(
        0.5, ge=0, le=1, description="matches less probable than this are not used"
    )
    confident_probability: float = Field(
        0.5,
        ge=0,
        le=1,
        description="the localiser is confident in a match this probable (0.5: more probable "
        "than every other tree together)",
    )
    init_min_trees: int = Field(
        1,
        ge=1,
        description="confident matches needed before the first pose (kidnapped start); with "
        "one, the heading comes from the map row's direction",
    )
    init_heading_window_m: float = Field(
        15.0,
        gt=0,
        description="a one-match first pose takes the mean heading over this distance (longer "
        "than a vehicle's weave: over 5 m the mean was off the row by up to 5 deg)",
    )
    init_heading_sigma_rad: float = Field(
        0.02,
        gt=0,
        description="1-sigma of that heading against the map row's direction, added to the "
        "spread of the yaw over the window",
    )
    init_min_span_m: float = Field(
        3.0, gt=0, description="the first pose's matches span at least this far"
    )
    init_window_m: float = Field(
        25.0, gt=0, description="the first pose uses confident matches this recent (travelled)"
    )
    gate_sigma: float = Field(
        4.0,
        gt=0,
        description="online: a match whose innovation exceeds this (Mahalanobis) is rejected",
    )
    robust_sigma: float = Field(
        2.0,
        gt=0,
        description="scale of the robust loss on whitened residuals (Cauchy offline, Huber fits)",
    )
    outlier_sigma: float = Field(
        8.0, gt=0, description="offline: matches with a whitened residual beyond this are left out"
    )
    trunk_outlier_probability: float = Field(
        0.1,
        ge=0,
        lt=1,
        description="online: prior share of right matches whose trunk pair is an outlier",
    )
    trunk_outlier_scale: float = Field(
        5.0,
        gt=1,
        description="online: an outlier trunk pair disagrees this many times the trunk noise",
    )
    reinit_after: int = Field(
        3, ge=1, description="online: consecutive rejected confident matches that restart the pose"
    )
    max_std_m: float = Field(
        3.0, gt=0, description="poses less certain than this (std_m) are not reported"
    )


class InventoryConfig(BaseModel):
    """Plants (one per physical tree) and their inventory across surveys (ours).

    Attributes
    ----------
    plant_reach_m : float
        Two per-side trees (of two passes) are one plant when their trunk estimates are at most
        this far apart; an observed tree farther than this from every plant may be a new tree.
    parallel_tolerance_rad : float
        Passes whose headings differ by more than this (modulo pi) never see the same line.
    line_min_overlap : float
        Two passes see the same line when at least this fraction of the shorter one's trees has a
        trunk within ``plant_reach_m`` of a trunk of the other.
    match_min_probability : float
        Matches of a survey at least this probable are used to align it to the map and are
        recorded in the history (when their trunk maps within ``plant_reach_m`` of the tree).
    pass_min_matches : int
        A query pass is localised (aligned, searched for changes) with at least this many
        such matches.
    align_window_m : float
        Scale of the along-pass window (Gaussian sigma) of the local query-to-map fits: the
        odometry frame of a query drifts, so each stretch is aligned by its own neighbours.
    empty_height_m : tuple of float
        Slice evidence at a plant's expected position: a max slice height below the first
        value is empty (nothing there), above the second is a tree; linear in between.
    empty_window_m : float
        Half-width of the window around the expected trunk position searched for a tree.
    change_min_probability : float
        A plant is reported missing (or an observation new) when at least this probable.
    reappear_min_likelihood, reappear_min_height_ratio : float
        An observation at a ``missing`` plant is that plant again only if its signature matches
        it (match likelihood at least this) and it is nearly as tall (at least this fraction
        of its height); otherwise it is a new tree (a replant where a tree was removed).
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    plant_reach_m: float = Field(1.5, gt=0, description="max trunk distance of one plant's sides")
    parallel_tolerance_rad: float = Field(
        0.35, gt=0, lt=1.5708, description="max heading difference (mod pi) of passes of one line"
    )
    line_min_overlap: float = Field(
        0.3, gt=0, le=1, description="fraction of coinciding trunks for two passes to share a line"
    )
    match_min_probability: float = Field(
        0.5, ge=0, le=1, description="matches used for alignment and recorded in the history"
    )
    pass_min_matches: int = Field(3, ge=2, description="matches a query pass needs to be aligned")
    align_window_m: float = Field(
        25.0, gt=0, description="along-pass sigma of the local query-to-map fits"
    )
    empty_height_m: tuple[float, float] = Field(
        (0.6, 1.1), description="slice heights: below = nothing there, above = a tree"
    )
    empty_window_m: float = Field(
        0.6, gt=0, description="half-width of the window searched at an expected trunk"
    )
    change_min_probability: float = Field(
        0.5, gt=0, le=1, description="probability above which a change is reported"
    )
    reappear_min_likelihood: float = Field(
        0.05, ge=0, le=1, description="match likelihood for a missing plant to be seen again"
    )
    reappear_min_height_ratio: float = Field(
        0.75, ge=0, description="height fraction for a missing plant to be seen again"
    )


class TreelocConfig(BaseModel):
    """The whole pipeline's settings, paper defaults.

    ``slices.slice_width_m`` is the one slice width: the segmentation takes it from there
    (giving ``segmentation.slice_width_m`` different from it is an error).
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    rows: RowConfig = Field(default_factory=RowConfig)
    ground: GroundConfig = Field(default_factory=GroundConfig)
    slices: SliceConfig = Field(default_factory=SliceConfig)
    segmentation: SegmentationConfig = Field(default_factory=SegmentationConfig)
    trees: TreeConfig = Field(default_factory=TreeConfig)
    localisation: LocaliserConfig = Field(default_factory=LocaliserConfig)
    calibration: CalibrationConfig = Field(default_factory=CalibrationConfig)
    self_calibration: SelfCalibrationConfig = Field(default_factory=SelfCalibrationConfig)
    pose: PoseConfig = Field(default_factory=PoseConfig)
    inventory: InventoryConfig = Field(default_factory=InventoryConfig)

    @model_validator(mode="before")
    @classmethod
    def _one_slice_width(cls, data: Any) -> Any:
        if not isinstance(data, dict):
            return data
        data = dict(data)
        sl = dict(data.get("slices") or {})
        seg = data.get("segmentation") or {}
        seg = dict(seg) if isinstance(seg, dict) else seg.model_dump()
        width = sl.get("slice_width_m", SliceConfig.model_fields["slice_width_m"].default)
        given = seg.get("slice_width_m")
        if given is not None and "slice_width_m" in sl and float(given) != float(width):
            raise ValueError(
                f"segmentation.slice_width_m ({given}) differs from slices.slice_width_m "
                f"({width}): set slices.slice_width_m only"
            )
        seg["slice_width_m"] = width if given is None or "slice_width_m" in sl else given
        if given is not None and "slice_width_m" not in sl:
            sl["slice_width_m"] = given
        data["slices"] = sl
        data["segmentation"] = seg
        return data

    @model_validator(mode="after")
    def _consistent(self) -> TreelocConfig:
        w = self.slices.slice_width_m
        seg = self.segmentation
        if seg.small_width_min_m < w:
            raise ValueError(f"segmentation.small_width_min_m must be at least one slice ({w} m)")
        if seg.gap_min_m < w:
            raise ValueError(f"segmentation.gap_min_m must be at least one slice ({w} m)")
        if self.slices.dma_narrow_m < w:
            raise ValueError(f"slices.dma_narrow_m must be at least one slice ({w} m)")
        lo, hi = self.trees.trunk_band_m
        if not 0 <= lo < hi:
            raise ValueError("trees.trunk_band_m must be (low, high) with 0 <= low < high")
        lo, hi = self.inventory.empty_height_m
        if not 0 <= lo < hi:
            raise ValueError("inventory.empty_height_m must be (low, high) with 0 <= low < high")
        return self

    def to_json(self) -> str:
        return self.model_dump_json(indent=1)


def parse_override(text: str) -> tuple[list[str], Any]:
    """``section.key=value`` -> (["section", "key"], value); value parsed as JSON, else a string."""
    key, sep, raw = text.partition("=")
    if not sep or not key.strip():
        raise InputError("--set", f"{text!r} is not section.key=value")
    try:
        value: Any = json.loads(raw)
    except json.JSONDecodeError:
        value = raw
    return [k for k in key.strip().split(".") if k], value


def _read_file(p: Path) -> dict[str, Any]:
    if not p.is_file():
        raise InputError(p, "no such config file")
    text = p.read_text(encoding="utf-8-sig")
    try:
        if p.suffix.lower() in (".yaml", ".yml"):
            import yaml

            data = yaml.safe_load(text)
        else:
            data = json.loads(text)
    except Exception as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise InputError(p, f"unreadable config ({first})") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise InputError(p, "a config file holds a mapping of sections")
    return data


def load_config(
    path: str | Path | None = None,
    overrides: list[str] | None = None,
    base: dict[str, Any] | None = None,
) -> TreelocConfig:
    """Read a config (JSON or YAML), apply ``section.key=value`` overrides, validate once.

    Parameters
    ----------
    path : a JSON (``.json``) or YAML (``.yaml``/``.yml``) file; None: the defaults.
    overrides : ``--set`` strings, applied in order after the file.
    base : a config dict to start from (e.g. a map's stored config) before the file.

    Every problem is one :class:`~treeloc.errors.InputError` line naming the file (or
    ``--set``) and the field.
    """
    data: dict[str, Any] = json.loads(json.dumps(base)) if base else {}
    if path is not None:
        for k, v in _read_file(Path(path)).items():
            if isinstance(v, dict) and isinstance(data.get(k), dict):
                data[k] = {**data[k], **v}
            else:
                data[k] = v
    for text in overrides or []:
        keys, value = parse_override(text)
        node = data
        for k in keys[:-1]:
            nxt = node.get(k)
            if not isinstance(nxt, dict):
                nxt = {}
                node[k] = nxt
            node = nxt
        node[keys[-1]] = value
    try:
        return TreelocConfig.model_validate(data)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(x) for x in first["loc"])
        msg = first["msg"].removeprefix("Value error, ")
        source: str | Path = path if path is not None else ("--set" if overrides else "<config>")
        raise InputError(source, f"{where}: {msg}" if where else msg) from None
