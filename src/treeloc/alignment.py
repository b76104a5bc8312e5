"""The query-to-map transform: a 2D similarity from matched trunk positions (ours).

A query survey lives in its own odometry frame, unrelated to the map's (CONTRACT: localisation
never relies on the query's absolute coordinates). Once trees are matched, the pairs (trunk in
the query frame, trunk of its map tree) fix the transform between the frames:
``map = s R(theta) query + t``. It is estimated by weighted least squares (Umeyama 1991) with
iteratively reweighted Huber weights, so a few wrong matches do not pull it, and the match
posteriors weight the pairs. A drifting odometry frame is handled by fitting locally (a window
of matches around a time), see :func:`fit_similarity`'s ``weights``, or by a
:class:`DriftingSimilarity`: one local similarity per keyframe along the survey, as estimated by
the platform pose (:mod:`treeloc.pose`), applied at each point's own time.

Used by the inventory (new trees placed in the map's frame) and by the platform pose.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

import numpy as np

__all__ = [
    "AlongTrackSimilarity",
    "DriftingSimilarity",
    "Interpolation",
    "Similarity2D",
    "fit_along_track",
    "fit_similarity",
]


@dataclass(frozen=True)
class Similarity2D:
    """``x_map = scale * R(theta) @ x_query + translation``.

    Attributes
    ----------
    scale : float
    theta : float
        Rotation, radians, counter-clockwise.
    translation : (2,) float64
    residual_m : float
        Weighted RMS of the inlier residuals of the fit (m).
    n_inliers : int
        Pairs with a full Huber weight at the end of the fit.
    """

    scale: float
    theta: float
    translation: np.ndarray
    residual_m: float = 0.0
    n_inliers: int = 0

    @property
    def rotation(self) -> np.ndarray:
        c, s = np.cos(self.theta), np.sin(self.theta)
        return np.array([[c, -s], [s, c]])

    def apply(self, xy: np.ndarray) -> np.ndarray:
        """(N, 2) query-frame points -> (N, 2) map-frame points."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        return self.scale * xy @ self.rotation.T + self.translation

    def apply_yaw(self, yaw: np.ndarray) -> np.ndarray:
        """Headings (rad) in the query frame -> in the map frame, wrapped to (-pi, pi]."""
        return np.angle(np.exp(1j * (np.asarray(yaw, dtype=np.float64) + self.theta)))

    def inverse(self) -> Similarity2D:
        inv_scale = 1.0 / self.scale
        r_inv = self.rotation.T
        t = -inv_scale * (r_inv @ self.translation)
        return Similarity2D(inv_scale, -self.theta, t, self.residual_m, self.n_inliers)

    @classmethod
    def identity(cls) -> Similarity2D:
        return cls(1.0, 0.0, np.zeros(2))


def _umeyama(src: np.ndarray, dst: np.ndarray, w: np.ndarray, with_scale: bool) -> Similarity2D:
    w = w / w.sum()
    mu_s = w @ src
    mu_d = w @ dst
    a = src - mu_s
    b = dst - mu_d
    cov = (b * w[:, None]).T @ a
    u, sv, vt = np.linalg.svd(cov)
    d = np.sign(np.linalg.det(u) * np.linalg.det(vt)) or 1.0
    diag = np.array([1.0, d])
    r = u @ np.diag(diag) @ vt
    var_s = float(w @ (a * a).sum(axis=1))
    scale = float((sv * diag).sum() / var_s) if with_scale and var_s > 0 else 1.0
    t = mu_d - scale * r @ mu_s
    return Similarity2D(scale, float(np.arctan2(r[1, 0], r[0, 0])), t)


def fit_similarity(
    query_xy: np.ndarray,
    map_xy: np.ndarray,
    weights: np.ndarray | None = None,
    with_scale: bool = True,
    huber_m: float = 0.3,
    iterations: int = 10,
) -> Similarity2D:
    """Robust weighted 2D similarity (or rigid, ``with_scale=False``) mapping query to map.

    Parameters
    ----------
    query_xy, map_xy : (N, 2) float
        Matched positions (N >= 2, not all at one point).
    weights : (N,) float, optional
        Prior weight of each pair (e.g. the match posterior); default 1.
    with_scale : bool
        Estimate the scale (odometry scale error) or keep it 1.
    huber_m : float
        Scale of the robust loss (m): Huber (``huber_m / r`` beyond it) for the first two
        rounds, then Cauchy (``1 / (1 + (r / huber_m)^2)``).
    iterations : int
        Reweighting rounds.

    Raises
    ------
    ValueError
        Fewer than 2 pairs with positive weight, or degenerate positions.
    """
    src = np.asarray(query_xy, dtype=np.float64).reshape(-1, 2)
    dst = np.asarray(map_xy, dtype=np.float64).reshape(-1, 2)
    if src.shape != dst.shape:
        raise ValueError("query_xy and map_xy must have the same shape")
    prior = np.ones(len(src)) if weights is None else np.asarray(weights, dtype=np.float64)
    ok = np.isfinite(src).all(axis=1) & np.isfinite(dst).all(axis=1) & (prior > 0)
    src, dst, prior = src[ok], dst[ok], prior[ok]
    if len(src) < 2 or np.ptp(src, axis=0).max() <= 0:
        raise ValueError("need at least 2 distinct matched positions")
    w = prior.copy()
    fit = _umeyama(src, dst, w, with_scale)
    r = np.zeros(len(src))
    for it in range(max(1, iterations)):
        r = np.linalg.norm(fit.apply(src) - dst, axis=1)
        # Huber at first (convex: a safe start), then Cauchy (redescending: wrong matches metres
        # away lose nearly all weight)
        robust = (
            np.where(r <= huber_m, 1.0, huber_m / np.maximum(r, 1e-12))
            if it < 2
            else 1.0 / (1.0 + (r / huber_m) ** 2)
        )
        w = prior * robust
        fit = _umeyama(src, dst, w, with_scale)
    r = np.linalg.norm(fit.apply(src) - dst, axis=1)
    inl = r <= huber_m
    rms = (
        float(np.sqrt(np.sum(prior[inl] * r[inl] ** 2) / max(prior[inl].sum(), 1e-12)))
        if inl.any()
        else float(np.sqrt(np.mean(r**2)))
    )
    return Similarity2D(fit.scale, fit.theta, fit.translation, rms, int(inl.sum()))


class Interpolation(StrEnum):
    """How a :class:`DriftingSimilarity` is evaluated between its keyframes."""

    HOLD = "hold"
    """The latest keyframe at or before the time (causal: a filtered estimate)."""
    LINEAR = "linear"
    """Linear between the two keyframes around the time (a smoothed estimate)."""


@dataclass(frozen=True)
class DriftingSimilarity:
    """A query-to-map similarity that drifts slowly along a survey.

    At keyframe ``k`` (time ``time[k]``) the transform is a similarity anchored at a query-frame
    point: ``x_map = position[k] + exp(log_scale[k]) R(theta[k]) (x_query - anchor[k])``. The
    anchor is the vehicle's query-frame position at the keyframe, so ``position[k]`` is its
    position in the map's frame and the parameters of neighbouring keyframes stay close however
    far the query frame's origin is. A point observed at time ``t`` is transformed by the
    keyframes around ``t`` (:class:`Interpolation`).

    Attributes
    ----------
    time : (K,) float64
        Keyframe times (s), strictly increasing.
    anchor : (K, 2) float64
        Query-frame anchor points (m).
    position : (K, 2) float64
        Their map-frame positions (m).
    theta : (K,) float64
        Rotations (rad, counter-clockwise), unwrapped along the keyframes.
    log_scale : (K,) float64
        Natural log of the scales (map metres per query metre).
    interpolation : Interpolation
    """

    time: np.ndarray
    anchor: np.ndarray
    position: np.ndarray
    theta: np.ndarray
    log_scale: np.ndarray
    interpolation: Interpolation = Interpolation.LINEAR

    def __post_init__(self) -> None:
        k = np.asarray(self.time).shape[0]
        shapes = (
            np.shape(self.anchor),
            np.shape(self.position),
            np.shape(self.theta),
            np.shape(self.log_scale),
        )
        if shapes != ((k, 2), (k, 2), (k,), (k,)) or k == 0:
            raise ValueError("DriftingSimilarity needs K >= 1 keyframes of matching shapes")
        if k > 1 and np.any(np.diff(self.time) <= 0):
            raise ValueError("keyframe times must be strictly increasing")

    def __len__(self) -> int:
        return int(np.asarray(self.time).shape[0])

    def at(self, k: int) -> Similarity2D:
        """The similarity of keyframe ``k`` as a :class:`Similarity2D`."""
        scale = float(np.exp(self.log_scale[k]))
        theta = float(self.theta[k])
        c, s = np.cos(theta), np.sin(theta)
        rot = np.array([[c, -s], [s, c]])
        t = np.asarray(self.position[k], dtype=np.float64) - scale * rot @ self.anchor[k]
        return Similarity2D(scale, theta, t)

    def keyframes(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Keyframes ``(k0, k1, a)`` (each (N,)) that transform points at times ``t`` (N,).

        The transform at ``t`` is ``(1 - a) T[k0] + a T[k1]``. Before the first keyframe and
        after the last, the end keyframe is used (held).
        """
        t = np.asarray(t, dtype=np.float64).ravel()
        kt = np.asarray(self.time, dtype=np.float64)
        n = kt.size
        k0 = np.clip(np.searchsorted(kt, t, side="right") - 1, 0, n - 1)
        if self.interpolation is Interpolation.HOLD or n == 1:
            return k0, k0, np.zeros(t.size)
        k1 = np.minimum(k0 + 1, n - 1)
        span = kt[k1] - kt[k0]
        a = np.where(span > 0, (t - kt[k0]) / np.where(span > 0, span, 1.0), 0.0)
        return k0, k1, np.clip(a, 0.0, 1.0)

    def _one(self, k: np.ndarray, xy: np.ndarray) -> np.ndarray:
        scale = np.exp(self.log_scale[k])
        c, s = np.cos(self.theta[k]), np.sin(self.theta[k])
        d = xy - self.anchor[k]
        return self.position[k] + scale[:, None] * np.column_stack(
            [c * d[:, 0] - s * d[:, 1], s * d[:, 0] + c * d[:, 1]]
        )

    def apply(self, xy: np.ndarray, t: np.ndarray) -> np.ndarray:
        """(N, 2) query-frame points observed at times ``t`` (N,) -> (N, 2) map-frame points."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        k0, k1, a = self.keyframes(np.broadcast_to(np.asarray(t, dtype=np.float64), xy.shape[:1]))
        return (1.0 - a)[:, None] * self._one(k0, xy) + a[:, None] * self._one(k1, xy)

    def rotation_at(self, t: np.ndarray) -> np.ndarray:
        """(N,) rotation (rad) at times ``t`` (N,)."""
        k0, k1, a = self.keyframes(t)
        return (1.0 - a) * self.theta[k0] + a * self.theta[k1]

    def apply_yaw(self, yaw: np.ndarray, t: np.ndarray) -> np.ndarray:
        """Query-frame headings (rad) at times ``t`` -> map-frame headings, wrapped to (-pi, pi]."""
        yaw = np.asarray(yaw, dtype=np.float64).ravel()
        theta = self.rotation_at(np.broadcast_to(np.asarray(t, dtype=np.float64), yaw.shape))
        return np.angle(np.exp(1j * (yaw + theta)))


@dataclass(frozen=True)
class AlongTrackSimilarity:
    """Local query-to-map transforms along a pass, for a drifting odometry frame (ours).

    The fit at anchor ``a`` weights each matched pair by its prior weight times
    ``exp(-(along - a)^2 / (2 window^2))``; a point at ``along`` is mapped by the two anchors
    around it and the results blended linearly, so the transform varies smoothly along the pass.

    Attributes
    ----------
    anchors : (A,) float64
        Along-pass positions of the local fits, increasing (m).
    fits : tuple of Similarity2D
        The fit at each anchor.
    """

    anchors: np.ndarray
    fits: tuple[Similarity2D, ...]

    def _blend(self, along: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        a = np.asarray(along, dtype=np.float64).ravel()
        if self.anchors.size == 1:
            z = np.zeros(a.size, np.int64)
            return z, z, np.zeros(a.size)
        hi = np.clip(np.searchsorted(self.anchors, a), 1, self.anchors.size - 1)
        lo = hi - 1
        span = self.anchors[hi] - self.anchors[lo]
        f = np.clip((a - self.anchors[lo]) / np.where(span > 0, span, 1.0), 0.0, 1.0)
        return lo, hi, f

    def _map(self, xy: np.ndarray, along: np.ndarray, inverse: bool) -> np.ndarray:
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        lo, hi, f = self._blend(along)
        fits = [g.inverse() if inverse else g for g in self.fits]
        # out = (1 - f) T_lo(x) + f T_hi(x)
        out = np.zeros_like(xy)
        for k in np.unique(np.concatenate([lo, hi])).tolist():
            m_lo, m_hi = lo == k, hi == k
            if m_lo.any():
                out[m_lo] += fits[k].apply(xy[m_lo]) * (1.0 - f[m_lo])[:, None]
            if m_hi.any():
                out[m_hi] += fits[k].apply(xy[m_hi]) * f[m_hi][:, None]
        return out

    def apply(self, xy: np.ndarray, along: np.ndarray) -> np.ndarray:
        """(N, 2) query-frame points at along-pass positions (N,) -> (N, 2) map-frame points."""
        return self._map(xy, along, inverse=False)

    def inverse_apply(self, map_xy: np.ndarray, along: np.ndarray) -> np.ndarray:
        """(N, 2) map-frame points expected at along-pass positions (N,) -> query frame."""
        return self._map(map_xy, along, inverse=True)


def fit_along_track(
    query_xy: np.ndarray,
    map_xy: np.ndarray,
    along: np.ndarray,
    weights: np.ndarray | None = None,
    window_m: float = 25.0,
    with_scale: bool = False,
    huber_m: float = 0.3,
) -> AlongTrackSimilarity:
    """Local robust fits (:func:`fit_similarity`) at anchors every ``window_m / 2`` along a pass.

    Parameters
    ----------
    query_xy, map_xy : (N, 2) float
        Matched positions, query frame and map frame.
    along : (N,) float
        Along-pass position of each pair in the query (m).
    weights : (N,) float, optional
        Prior weight of each pair (e.g. the match posterior).
    window_m : float
        Gaussian sigma of the along-pass window of each fit (m).
    with_scale, huber_m
        As for :func:`fit_similarity` (rigid by default: a short, nearly straight stretch of
        trunks fixes a rotation and a shift better than a scale).

    Raises
    ------
    ValueError
        Fewer than 2 distinct pairs with positive weight.
    """
    s = np.asarray(along, dtype=np.float64).ravel()
    prior = np.ones(s.size) if weights is None else np.asarray(weights, dtype=np.float64).ravel()
    ok = np.isfinite(s) & (prior > 0)
    if ok.sum() < 2:
        raise ValueError("need at least 2 distinct matched positions")
    lo, hi = float(s[ok].min()), float(s[ok].max())
    step = max(0.5 * window_m, 1e-6)
    n = max(1, int(np.ceil((hi - lo) / step)) + 1)
    anchors = lo + step * np.arange(n) if n > 1 else np.array([0.5 * (lo + hi)])
    fits = []
    for a in anchors:
        w = prior * np.exp(-0.5 * ((s - a) / window_m) ** 2)
        w = np.where(ok, np.maximum(w, 1e-12 * prior), 0.0)
        fits.append(fit_similarity(query_xy, map_xy, w, with_scale=with_scale, huber_m=huber_m))
    return AlongTrackSimilarity(np.asarray(anchors, dtype=np.float64), tuple(fits))
