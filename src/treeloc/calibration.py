"""Self-calibration of the match likelihood from repeat surveys, without truth (ours; paper 4.1).

The paper calibrates ``L(d) = P(D_same > d)`` from hand-matched repeat scans. We find the
same-tree pairs ourselves, from correspondences that are unambiguous without any likelihood:

* ``SEQUENCE_MATCHING``: exhaustive sequence matching of ``sequence_length`` trees (Table 2
  shows it unambiguous at length >= 10), both scan directions, keeping windows whose best map
  window beats every other by ``margin`` (:mod:`treeloc.sequence_matching`);
* ``HMM_SMOOTHER`` (rows too short for such sequences): offline localisation with the current
  likelihood (from the paper's noise model at first), keeping matches whose smoothed
  probability is at least ``smoother_min_probability``, recalibrating, a few rounds.

A match to a reverse (mirrored) state is a tree seen in mirrored order: its difference is taken
against the mirrored map signature.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from treeloc.config import (
    CalibrationConfig,
    DifferenceScale,
    DirectionModel,
    LocaliserConfig,
    SelfCalibrationConfig,
)
from treeloc.likelihood import (
    MatchLikelihood,
    calibrate,
    default_match_likelihood,
    paired_differences,
    scale_differences,
)
from treeloc.localise import localise_offline
from treeloc.sequence_matching import best_windows
from treeloc.signatures import Signatures, signature_difference_many_vs_many

__all__ = [
    "SelfCalibration",
    "SelfCalibrationMethod",
    "confident_sequence_matches",
    "self_calibrate",
]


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
    reversed : (M,) bool
        The correspondence is in mirrored order (compared with the mirrored map signature).
    """

    likelihood: MatchLikelihood
    obs_index: np.ndarray
    map_index: np.ndarray
    same_diffs: np.ndarray
    reversed: np.ndarray


def confident_sequence_matches(
    obs: Signatures,
    map_sigs: Signatures,
    row_starts: np.ndarray,
    length: int = 10,
    margin: float = 1.5,
    scale: DifferenceScale = DifferenceScale.RAW,
    mirrored: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """Confident (observation, map tree) pairs from exhaustive sequence matching.

    Parameters
    ----------
    obs : Signatures
        T observations in observation order.
    map_sigs : Signatures
        N map signatures.
    row_starts : (R,) int
    length, margin : a window is confident when its best map window (inside one map row) costs
        less than ``1 / margin`` of any other at least ``length`` trees away.
    scale : DifferenceScale
    mirrored : bool
        Match in mirrored order against the mirrored map signatures (reverse gear).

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
    row_of = np.repeat(np.arange(bounds.size - 1), np.diff(bounds))
    w = best_windows(d, row_of, int(length), mirrored=bool(mirrored))
    ok = w.confident(float(margin))
    if not ok.any():
        z = np.zeros(0, dtype=np.int64)
        return z, z.copy()
    k = np.arange(w.length)
    pairs_o = (w.window_start[ok, None] + k[None, :]).ravel()
    pairs_m = w.trees()[ok].ravel()
    key = np.unique(pairs_o * n + pairs_m)
    return key // n, key % n


def self_calibrate(
    obs: Signatures,
    map_sigs: Signatures,
    row_starts: np.ndarray,
    method: SelfCalibrationMethod = SelfCalibrationMethod.SEQUENCE_MATCHING,
    cfg: CalibrationConfig | None = None,
    settings: SelfCalibrationConfig | None = None,
    localiser_cfg: LocaliserConfig | None = None,
) -> SelfCalibration:
    """Match likelihood without truth, from confident correspondences (module docstring).

    Parameters
    ----------
    obs : Signatures
        Observations of a repeat survey, in observation order.
    map_sigs : Signatures
        The map's signatures.
    row_starts : (R,) int
    method : SelfCalibrationMethod
    cfg : CalibrationConfig
        How the table is built (scale, size, floor).
    settings : SelfCalibrationConfig
        Sequence length and margin; smoother threshold and rounds.
    localiser_cfg : LocaliserConfig, optional
        For the smoother (default: the default config with the mirrored direction model).

    Returns
    -------
    SelfCalibration

    Raises
    ------
    ValueError
        Fewer than 2 confident correspondences.
    """
    cfg = cfg or CalibrationConfig()
    settings = settings or SelfCalibrationConfig()
    method = SelfCalibrationMethod(method)
    n = len(map_sigs)
    both = Signatures.concatenate([map_sigs, map_sigs.mirrored()])
    if method is SelfCalibrationMethod.SEQUENCE_MATCHING:
        length, margin = settings.sequence_length, settings.margin
        fo, fm = confident_sequence_matches(obs, map_sigs, row_starts, length, margin, cfg.scale)
        ro, rm = confident_sequence_matches(
            obs, map_sigs, row_starts, length, margin, cfg.scale, mirrored=True
        )
        oi = np.concatenate([fo, ro])
        states = np.concatenate([fm, rm + n])
        if oi.size < 2:
            raise ValueError("self-calibration found fewer than 2 confident correspondences")
        same = _pair_diffs(obs, both, oi, states, cfg.scale)
        return SelfCalibration(calibrate(same, cfg=cfg), oi, states % n, same, states >= n)

    lcfg = localiser_cfg or LocaliserConfig(direction=DirectionModel.MIRRORED)
    lik = default_match_likelihood(cfg=cfg)
    result = None
    for _ in range(settings.smoother_iterations):
        matches = localise_offline(map_sigs, row_starts, obs, lik, lcfg)
        keep = np.flatnonzero(matches.probability >= settings.smoother_min_probability)
        if keep.size < 2:
            raise ValueError("self-calibration found fewer than 2 confident correspondences")
        # MIRRORED states >= N are trees seen in reverse: compare with the mirrored signature
        states = matches.state[keep]
        same = _pair_diffs(obs, both, keep, states, cfg.scale)
        lik = calibrate(same, cfg=cfg)
        result = SelfCalibration(lik, keep.astype(np.int64), states % n, same, states >= n)
    assert result is not None
    return result


def _pair_diffs(
    obs: Signatures, ref: Signatures, oi: np.ndarray, mi: np.ndarray, scale: DifferenceScale
) -> np.ndarray:
    if oi.size == 0:
        return np.zeros(0)
    a = obs.take(oi)
    b = ref.take(mi)
    raw = paired_differences(a.values, a.offsets, b.values, b.offsets)
    return scale_differences(raw, a.lengths, b.lengths, scale)
