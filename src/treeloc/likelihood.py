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
* :func:`treeloc.calibration.self_calibrate` (ours): no truth; confident correspondences from
  long-sequence matching (exhaustive sequence matching of length >= 10, Table 2, or the HMM
  smoother), whose differences are calibrated.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numba
import numpy as np

from treeloc._kernels import FASTMATH, aligned_l1, lookup_one, sized_kernel
from treeloc.config import CalibrationConfig, DifferenceScale, NoiseModel
from treeloc.signatures import Signatures

__all__ = [
    "CalibrationConfig",
    "DifferenceScale",
    "MatchLikelihood",
    "NoiseModel",
    "calibrate",
    "default_match_likelihood",
    "lookup_index",
    "noisy_copy",
    "scale_differences",
    "simulate_same_tree_differences",
    "typical_profiles",
]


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
        flat = np.ascontiguousarray(arr.ravel())
        out = _interp_floor.sized(flat.size)(flat, self.d, self.value, self.floor, *self.index)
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


@sized_kernel()
def _interp_floor(x, xp, fp, floor, bucket, x0, inv_h):
    out = np.empty(x.size)
    for i in numba.prange(x.size):
        out[i] = lookup_one(x[i], xp, fp, floor, bucket, x0, inv_h)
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
    raw = paired_differences(sa.values, sa.offsets, sb.values, sb.offsets)
    return scale_differences(raw, sa.lengths, sb.lengths, scale)


@numba.njit(cache=True, fastmath=FASTMATH)
def paired_differences(va, oa, vb, ob):
    n = oa.size - 1
    out = np.empty(n)
    for i in range(n):
        out[i] = aligned_l1(va[oa[i] : oa[i + 1]], vb[ob[i] : ob[i + 1]])
    return out


def default_match_likelihood(
    noise: NoiseModel | None = None, cfg: CalibrationConfig | None = None
) -> MatchLikelihood:
    """Match likelihood without calibration data, from the paper's noise model (Sec. 4.4).

    Deterministic (the noise model is seeded): computed once per process and configuration;
    the table of the default noise model and configuration ships with the package
    (``treeloc/data/default_match_likelihood.json``, tested equal to the computed one), so
    mapping does not simulate it every time.
    """
    noise, cfg = noise or NoiseModel(), cfg or CalibrationConfig()
    if noise == NoiseModel() and cfg == CalibrationConfig():
        return _shipped_default()
    return _default_match_likelihood(noise, cfg)


@functools.lru_cache(maxsize=1)
def _shipped_default() -> MatchLikelihood:
    import json
    from importlib.resources import files

    table = json.loads(files("treeloc").joinpath("data/default_match_likelihood.json").read_text())
    return MatchLikelihood.from_table(table)


@functools.lru_cache(maxsize=8)
def _default_match_likelihood(noise: NoiseModel, cfg: CalibrationConfig) -> MatchLikelihood:
    return calibrate(simulate_same_tree_differences(noise, cfg.scale), cfg=cfg)
