"""Self-similarity distributions and the match likelihood (paper 3.3, 4.1; Fig. 8, 11).

The likelihood that a map tree is the observed tree, given the signature difference d of the
two, is ``L(d) = P(D_same > d)``: one minus the empirical CDF of the differences between
signatures of *the same* tree scanned twice (Fig. 8). We store it as a compact monotone table
(sorted sample quantiles ``d_m`` with ``L(d_m) = 1 - m / M``), interpolate linearly between
them, and floor it so no tree is ever ruled out (a floor relative to ``L(0) = 1``).

Difference scale: the L1 difference of Eq. 2 grows with the signature length, so a single
table mixes short and long trees. ``DifferenceScale.RAW`` is the paper's form (metres summed
over slices, the default); ``DifferenceScale.PER_SLICE`` divides d by the longer signature's
length (mean absolute difference per slice, metres) before the lookup. Measured on synthetic
maps, PER_SLICE is no better than RAW (worse at twice the paper's noise; see
:class:`CalibrationConfig`): the length mismatch itself is informative.

Three ways to get a table:

* :func:`calibrate` from same-tree differences (truth, or from confident matches);
* :func:`default_match_likelihood`: no data; simulated from the paper's noise model (slice
  height noise std 0.25 m, boundary noise std 1 slice, Sec. 4.4): typical smooth signatures
  (18-32 slices, 3-7 m) are cut twice with jittered boundaries and noisy heights and the
  differences of the two copies are calibrated;
* :func:`self_calibrate` (ours): no truth; confident correspondences from long-sequence
  matching (exhaustive sequence matching of length >= 10, Table 2, or the HMM smoother),
  whose differences are calibrated.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum

import numba
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from treeloc.signatures import (
    FASTMATH,
    Signatures,
    _aligned_l1,
    serial_below,
    signature_difference_many_vs_many,
)

__all__ = [
    "CalibrationConfig",
    "DifferenceScale",
    "MatchLikelihood",
    "NoiseModel",
    "SelfCalibration",
    "SelfCalibrationMethod",
    "calibrate",
    "confident_sequence_matches",
    "default_match_likelihood",
    "lookup_index",
    "noisy_copy",
    "scale_differences",
    "self_calibrate",
    "simulate_same_tree_differences",
    "typical_profiles",
]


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


@dataclass(frozen=True)
class MatchLikelihood:
    """Monotone non-increasing L(d) = P(D_same > d), floored (Fig. 8).

    Parameters
    ----------
    d : (M+1,) float64
        Non-decreasing difference knots (sample quantiles of same-tree differences).
    value : (M+1,) float64
        Non-increasing L at the knots, in [floor, 1].
    floor : float
        Lower bound of L (also beyond the last knot).
    scale : DifferenceScale
        Scale of ``d`` (RAW metres*slices, or PER_SLICE metres).
    """

    d: np.ndarray
    value: np.ndarray
    floor: float
    scale: DifferenceScale = DifferenceScale.RAW
    index: tuple = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        d = np.ascontiguousarray(self.d, dtype=np.float64)
        v = np.ascontiguousarray(self.value, dtype=np.float64)
        if d.ndim != 1 or d.shape != v.shape or d.size < 2:
            raise ValueError("d and value must be (M+1,) with M >= 1")
        if np.any(np.diff(d) < 0) or np.any(np.diff(v) > 0):
            raise ValueError("d must be non-decreasing and value non-increasing")
        if not 0 < self.floor <= 1:
            raise ValueError("floor must be in (0, 1]")
        d.flags.writeable = False
        v.flags.writeable = False
        object.__setattr__(self, "d", d)
        object.__setattr__(self, "value", np.maximum(v, self.floor))
        object.__setattr__(self, "scale", DifferenceScale(self.scale))
        object.__setattr__(self, "index", lookup_index(d))

    def __call__(self, d: np.ndarray) -> np.ndarray:
        """L at (already scaled) differences ``d`` (any shape) -> same shape, in [floor, 1]."""
        arr = np.asarray(d, dtype=np.float64)
        with serial_below(arr.size):
            out = _interp_floor(arr.ravel(), self.d, self.value, self.floor, *self.index)
        return out.reshape(arr.shape)

    def of_raw(
        self, raw_d: np.ndarray, obs_length: int | np.ndarray, map_lengths: np.ndarray
    ) -> np.ndarray:
        """L of raw Eq. 2 differences, applying this table's scale (lengths in slices)."""
        return self(scale_differences(raw_d, obs_length, map_lengths, self.scale))

    def to_table(self) -> dict[str, np.ndarray | float | str]:
        """Plain arrays / scalars, e.g. to store in the map file."""
        return {
            "d": np.array(self.d),
            "value": np.array(self.value),
            "floor": float(self.floor),
            "scale": self.scale.value,
        }

    @classmethod
    def from_table(cls, table: dict) -> MatchLikelihood:
        """Inverse of :meth:`to_table`."""
        return cls(
            np.asarray(table["d"]),
            np.asarray(table["value"]),
            float(table["floor"]),
            DifferenceScale(str(table["scale"])),
        )


def lookup_index(xp: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Bucket index over the knots ``xp`` for O(1) exact interpolation.

    Returns ``(bucket, x0, inv_h)``: for ``v`` in bucket ``g = int((v - x0) * inv_h)``, the
    knot interval holding ``v`` is at or after ``bucket[g]`` (a few steps at most).
    """
    m = xp.size
    g = 4 * m
    span = float(xp[-1] - xp[0])
    inv_h = g / span if span > 0 else 0.0
    edges = xp[0] + np.arange(g + 1) * (span / g)
    bucket = np.clip(np.searchsorted(xp, edges, side="right") - 1, 0, m - 2).astype(np.int64)
    return bucket, float(xp[0]), inv_h


@numba.njit(cache=True, inline="always")
def _lookup_one(v, xp, fp, floor, bucket, x0, inv_h):
    m = xp.size
    if v <= xp[0]:
        return fp[0]
    if v >= xp[m - 1]:
        return floor
    g = int((v - x0) * inv_h)
    if g >= bucket.size:
        g = bucket.size - 1
    j = bucket[g]
    while j < m - 2 and xp[j + 1] <= v:
        j += 1
    dx = xp[j + 1] - xp[j]
    y = fp[j] + (fp[j + 1] - fp[j]) * (v - xp[j]) / dx if dx > 0 else fp[j + 1]
    return y if y > floor else floor


@numba.njit(cache=True, parallel=True)
def _interp_floor(x, xp, fp, floor, bucket, x0, inv_h):
    out = np.empty(x.size)
    for i in numba.prange(x.size):
        out[i] = _lookup_one(x[i], xp, fp, floor, bucket, x0, inv_h)
    return out


def scale_differences(
    raw_d: np.ndarray,
    obs_length: int | np.ndarray,
    map_lengths: np.ndarray | int,
    scale: DifferenceScale,
) -> np.ndarray:
    """Apply a :class:`DifferenceScale` to raw Eq. 2 differences (PER_SLICE: / longer length)."""
    raw = np.asarray(raw_d, dtype=np.float64)
    if DifferenceScale(scale) is DifferenceScale.RAW:
        return raw
    longer = np.maximum(np.maximum(obs_length, map_lengths), 1)
    return raw / longer


def calibrate(
    same_diffs: np.ndarray,
    different_diffs: np.ndarray | None = None,
    cfg: CalibrationConfig | None = None,
) -> MatchLikelihood:
    """Match likelihood from a sample of same-tree differences (Sec. 4.1, Fig. 8).

    Parameters
    ----------
    same_diffs : (M,) float
        Differences (already in ``cfg.scale``) between signatures of the same tree.
    different_diffs : (M2,) float, optional
        Differences between different trees. Not needed for L (which is the paper's
        ``P(D_same > d)``); used only to check that the two distributions are separated
        (raises ValueError if the same-tree median is not below the different-tree median).
    cfg : CalibrationConfig

    Returns
    -------
    MatchLikelihood
    """
    cfg = cfg or CalibrationConfig()
    same = np.asarray(same_diffs, dtype=np.float64).ravel()
    same = same[np.isfinite(same)]
    if same.size < 2:
        raise ValueError("need at least 2 finite same-tree differences to calibrate")
    if different_diffs is not None:
        diff = np.asarray(different_diffs, dtype=np.float64).ravel()
        if diff.size and np.median(same) >= np.median(diff):
            raise ValueError("same-tree differences are not smaller than different-tree ones")
    m = min(cfg.n_quantiles, same.size) - 1
    levels = np.linspace(0.0, 1.0, m + 1)
    knots = np.quantile(same, levels)
    knots = np.maximum.accumulate(knots)
    value = 1.0 - levels
    return MatchLikelihood(knots, value, cfg.floor_relative, cfg.scale)


# --- The paper's noise model: typical signatures and noisy copies ---------------------------


def typical_profiles(
    n: int,
    rng: np.random.Generator,
    length_range: tuple[int, int] = (18, 32),
    height_range_m: tuple[float, float] = (3.0, 7.0),
    margin_slices: int = 5,
) -> list[np.ndarray]:
    """Smooth synthetic tree height profiles, with a margin of neighbouring canopy.

    Each profile is ``(L + 2 * margin,)``: a crown of L slices (uniform in ``length_range``)
    whose height is a sum of a few random bumps scaled to a top uniform in
    ``height_range_m``, continued on both sides by the flank of a neighbouring canopy (a
    touching tree) or the ground (a gap), so that a boundary shift brings in realistic slices.
    The crown is ``profile[margin : margin + L]``.
    """
    out = []
    for _ in range(n):
        length = int(rng.integers(length_range[0], length_range[1] + 1))
        top = rng.uniform(*height_range_m)
        x = np.linspace(-1.0, 1.0, length + 2 * margin_slices)
        core = np.abs(x) <= 1.0 * length / (length + 2 * margin_slices)
        shape = np.zeros_like(x)
        for _ in range(int(rng.integers(2, 5))):
            c = rng.uniform(-0.5, 0.5) * length / (length + 2 * margin_slices)
            w = rng.uniform(0.15, 0.45) * length / (length + 2 * margin_slices)
            shape += rng.uniform(0.5, 1.0) * np.exp(-0.5 * ((x - c) / w) ** 2)
        shape /= shape[core].max()
        prof = top * np.clip(shape, 0.0, None)
        prof[core] = np.maximum(prof[core], 0.35 * top)
        # flanks: a neighbour's canopy (heights like ours) or a gap (ground)
        for side in (slice(0, margin_slices), slice(-margin_slices, None)):
            if rng.random() < 0.6:
                prof[side] = np.maximum(prof[side], rng.uniform(0.5, 0.9) * top)
            else:
                prof[side] = rng.uniform(0.0, 0.3, size=margin_slices)
        out.append(prof)
    return out


def noisy_copy(
    profile: np.ndarray,
    rng: np.random.Generator,
    height_noise_m: float = 0.25,
    boundary_noise_slices: float = 1.0,
    margin_slices: int = 5,
    min_length: int = 3,
) -> np.ndarray:
    """One scan of a tree: jitter both boundaries (Gaussian, rounded) and add height noise.

    Parameters
    ----------
    profile : (L + 2 * margin,) float
        From :func:`typical_profiles`.
    rng : numpy Generator

    Returns
    -------
    (L',) float64
        Noisy signature (heights clipped at 0).
    """
    n = profile.size
    lo = margin_slices + int(np.rint(rng.normal(0.0, boundary_noise_slices)))
    hi = n - margin_slices + int(np.rint(rng.normal(0.0, boundary_noise_slices)))
    lo = int(np.clip(lo, 0, n - min_length))
    hi = int(np.clip(hi, lo + min_length, n))
    sig = profile[lo:hi] + rng.normal(0.0, height_noise_m, size=hi - lo)
    return np.clip(sig, 0.0, None)


def simulate_same_tree_differences(
    noise: NoiseModel | None = None, scale: DifferenceScale = DifferenceScale.RAW
) -> np.ndarray:
    """(n_pairs,) differences between two noisy copies of the same typical tree."""
    noise = noise or NoiseModel()
    rng = np.random.default_rng(noise.seed)
    profiles = typical_profiles(noise.n_pairs, rng)
    a = [noisy_copy(p, rng, noise.height_noise_m, noise.boundary_noise_slices) for p in profiles]
    b = [noisy_copy(p, rng, noise.height_noise_m, noise.boundary_noise_slices) for p in profiles]
    sa = Signatures.from_list(a)
    sb = Signatures.from_list(b)
    raw = _paired_differences(sa.values, sa.offsets, sb.values, sb.offsets)
    return scale_differences(raw, sa.lengths, sb.lengths, scale)


@numba.njit(cache=True, fastmath=FASTMATH)
def _paired_differences(va, oa, vb, ob):
    n = oa.size - 1
    out = np.empty(n)
    for i in range(n):
        out[i] = _aligned_l1(va[oa[i] : oa[i + 1]], vb[ob[i] : ob[i + 1]])
    return out


def default_match_likelihood(
    noise: NoiseModel | None = None, cfg: CalibrationConfig | None = None
) -> MatchLikelihood:
    """Match likelihood without calibration data, from the paper's noise model (Sec. 4.4)."""
    cfg = cfg or CalibrationConfig()
    return calibrate(simulate_same_tree_differences(noise, cfg.scale), cfg=cfg)


# --- Self-calibration (ours) ------------------------------------------------------------------


class SelfCalibrationMethod(StrEnum):
    """Where the confident correspondences of :func:`self_calibrate` come from."""

    SEQUENCE_MATCHING = "sequence_matching"
    HMM_SMOOTHER = "hmm_smoother"


@dataclass(frozen=True)
class SelfCalibration:
    """Result of :func:`self_calibrate`.

    Parameters
    ----------
    likelihood : MatchLikelihood
        Calibrated from the confident correspondences.
    obs_index, map_index : (M,) int64
        The confident correspondences (observation i <-> map tree j).
    same_diffs : (M,) float64
        Their differences (in the likelihood's scale).
    """

    likelihood: MatchLikelihood
    obs_index: np.ndarray
    map_index: np.ndarray
    same_diffs: np.ndarray


def confident_sequence_matches(
    obs: Signatures,
    map_sigs: Signatures,
    row_starts: np.ndarray,
    length: int = 10,
    margin: float = 1.5,
    scale: DifferenceScale = DifferenceScale.RAW,
    mirrored: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """Exhaustive sequence matching (Sec. 4.3, Table 2) keeping only unambiguous windows.

    Every window of ``length`` consecutive observations is compared with every window of
    ``length`` consecutive map trees inside one row (cost: sum of the scaled Eq. 2
    differences). A window is *confident* when its second-best cost (excluding map windows
    overlapping the best) is at least ``margin`` times the best; its ``length`` pairs are kept.

    Parameters
    ----------
    obs : Signatures
        T observations in observation order.
    map_sigs : Signatures
        N map trees.
    row_starts : (R,) int
        First tree of each row.
    length, margin : window length and ambiguity ratio.
    scale : DifferenceScale
    mirrored : bool
        The observations were scanned in reverse: observation t + k is compared with map tree
        j - k and the mirrored map signature.

    Returns
    -------
    obs_index, map_index : (M,) int64
        Unique confident pairs, sorted by observation.

    Notes
    -----
    Memory and time O(T N): meant for calibration on a part of the map (a few thousand trees).
    """
    ref = map_sigs.mirrored() if mirrored else map_sigs
    raw = signature_difference_many_vs_many(obs, ref)
    d = scale_differences(raw, obs.lengths[:, None], ref.lengths[None, :], scale)
    n = len(map_sigs)
    bounds = np.append(np.asarray(row_starts, dtype=np.int64), n)
    pairs_o, pairs_m = _sequence_windows(d, bounds, int(length), float(margin), bool(mirrored))
    if pairs_o.size == 0:
        return pairs_o, pairs_m
    key = np.unique(pairs_o * n + pairs_m)
    return key // n, key % n


@numba.njit(cache=True)
def _sequence_windows(d, bounds, length, margin, mirrored):
    t_len, n = d.shape
    po = []
    pm = []
    for t in range(t_len - length + 1):
        best = np.inf
        best_j = -1
        costs = np.full(n, np.inf)
        for r in range(bounds.size - 1):
            lo = bounds[r]
            hi = bounds[r + 1]
            for j in range(lo, hi):
                if mirrored:
                    if j - (length - 1) < lo:
                        continue
                elif j + length > hi:
                    continue
                c = 0.0
                for k in range(length):
                    c += d[t + k, j - k] if mirrored else d[t + k, j + k]
                costs[j] = c
                if c < best:
                    best = c
                    best_j = j
        if best_j < 0:
            continue
        second = np.inf
        for j in range(n):
            if abs(j - best_j) >= length and costs[j] < second:
                second = costs[j]
        if second >= margin * best:
            for k in range(length):
                po.append(t + k)
                pm.append(best_j - k if mirrored else best_j + k)
    return np.array(po, dtype=np.int64), np.array(pm, dtype=np.int64)


def self_calibrate(
    obs: Signatures,
    map_sigs: Signatures,
    row_starts: np.ndarray,
    method: SelfCalibrationMethod = SelfCalibrationMethod.SEQUENCE_MATCHING,
    cfg: CalibrationConfig | None = None,
    length: int = 10,
    margin: float = 1.5,
    min_probability: float = 0.99,
    iterations: int = 2,
    localiser_cfg: object | None = None,
) -> SelfCalibration:
    """Match likelihood without truth, from confident long-sequence correspondences (ours).

    Parameters
    ----------
    obs : Signatures
        Observations of a repeat survey, in observation order (one pass direction).
    map_sigs : Signatures
        The map's signatures.
    row_starts : (R,) int
    method : SelfCalibrationMethod
        SEQUENCE_MATCHING: :func:`confident_sequence_matches` (length >= 10, Table 2), both
        scan directions. HMM_SMOOTHER: offline localisation with the current likelihood
        (starting from :func:`default_match_likelihood`), keeping observations whose smoothed
        probability is >= ``min_probability``, recalibrating, ``iterations`` times.
    cfg : CalibrationConfig
    length, margin : sequence matching parameters.
    min_probability, iterations : smoother parameters.
    localiser_cfg : treeloc.localise.LocaliserConfig, optional
        For the smoother (default: the default config, undirected).

    Returns
    -------
    SelfCalibration
    """
    cfg = cfg or CalibrationConfig()
    method = SelfCalibrationMethod(method)
    if method is SelfCalibrationMethod.SEQUENCE_MATCHING:
        fo, fm = confident_sequence_matches(obs, map_sigs, row_starts, length, margin, cfg.scale)
        ro, rm = confident_sequence_matches(
            obs, map_sigs, row_starts, length, margin, cfg.scale, mirrored=True
        )
        same = np.concatenate(
            [
                _pair_diffs(obs, map_sigs, fo, fm, cfg.scale),
                _pair_diffs(obs, map_sigs.mirrored(), ro, rm, cfg.scale),
            ]
        )
        oi = np.concatenate([fo, ro])
        mi = np.concatenate([fm, rm])
        if same.size < 2:
            raise ValueError("self-calibration found fewer than 2 confident correspondences")
        return SelfCalibration(calibrate(same, cfg=cfg), oi, mi, same)

    from treeloc.localise import DirectionModel, LocaliserConfig, localise_offline

    lcfg = localiser_cfg or LocaliserConfig(direction=DirectionModel.MIRRORED)
    lik = default_match_likelihood(cfg=cfg)
    n = len(map_sigs)
    both = Signatures.concatenate([map_sigs, map_sigs.mirrored()])
    result = None
    for _ in range(max(1, iterations)):
        best, prob = localise_offline(map_sigs, row_starts, obs, lik, lcfg)
        keep = np.flatnonzero(prob >= min_probability)
        if keep.size < 2:
            raise ValueError("self-calibration found fewer than 2 confident correspondences")
        # MIRRORED states >= N are trees seen in reverse: compare with the mirrored signature
        states = best[keep] if lcfg.direction is DirectionModel.MIRRORED else best[keep] % n
        trees = states % n
        same = _pair_diffs(obs, both, keep, states, cfg.scale)
        lik = calibrate(same, cfg=cfg)
        result = SelfCalibration(lik, keep.astype(np.int64), trees.astype(np.int64), same)
    assert result is not None
    return result


def _pair_diffs(
    obs: Signatures, ref: Signatures, oi: np.ndarray, mi: np.ndarray, scale: DifferenceScale
) -> np.ndarray:
    if oi.size == 0:
        return np.zeros(0)
    a = obs.take(oi)
    b = ref.take(mi)
    raw = _paired_differences(a.values, a.offsets, b.values, b.offsets)
    return scale_differences(raw, a.lengths, b.lengths, scale)
