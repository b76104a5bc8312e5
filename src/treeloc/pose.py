"""Platform pose: where the vehicle is in the map's frame, from matched trees (ours).

The paper's title promises tree *and platform* localisation; this module does the second. A
query survey lives in its own odometry frame, which drifts with respect to the map's (a few
tenths of a degree of heading and a few tenths of a percent of scale per hundred metres). The
matched trees (trunk in the query frame, trunk of its map tree, posterior of the match) tie the
two frames together wherever the vehicle passes trees; the odometry carries the pose between
them and through the headland turns.

Model. The query-to-map transform is a :class:`~treeloc.alignment.DriftingSimilarity` with a
keyframe every ``keyframe_spacing_m`` travelled (and every ``keyframe_turn_rad`` turned). Its
state at keyframe ``k`` is ``x_k = (p_k, theta_k, lambda_k)``: ``p_k`` (2,) the vehicle's
map-frame position, ``theta_k`` the rotation and ``lambda_k`` the log scale of the odometry.

* Motion (odometry), between keyframes ``k`` and ``k + 1`` with query-frame positions ``q``::

      p_{k+1} = p_k + exp(lambda_k) R(theta_k) (q_{k+1} - q_k) + w_p
      theta_{k+1} = theta_k + w_theta,    lambda_{k+1} = lambda_k + w_lambda

  random walks of variance ``sigma_p^2 d``, ``sigma_theta^2 d + sigma_turn^2 a`` and
  ``sigma_lambda^2 d`` for ``d`` metres travelled and ``a`` radians turned.
* Trees: a match ``j`` (query trunk ``t_j``, map trunk ``m_j``, posterior ``w_j``) seen at
  keyframe ``k``::

      m_j = p_k + exp(lambda_k) R(theta_k) (t_j - q_k) + v_j,    v_j ~ N(0, C_j / w_j)

  with ``C_j`` = ``diag(sigma_along^2, sigma_lateral^2)`` turned to the map row's direction at
  the tree (trunk estimates disagree along a row far more than across it).

Online (filtering, each pose from the data up to its time): an extended Kalman filter over the
keyframes. A match is used from the time of its tree's last point (its segmentation may use the
whole pass) and only if its filtered posterior is at least ``min_probability``. Kidnapped start:
there is no pose until the localiser is confident (``init_min_trees`` matches of posterior
``>= confident_probability`` spanning ``init_min_span_m``), then a robust similarity fit of
those matches (:func:`~treeloc.alignment.fit_similarity`) starts the filter. Each match is an
inlier (noise ``C_j``) with prior probability ``w_j (1 - trunk_outlier_probability)``, else an
outlier (a wrong match, or a trunk estimate metres off along the row) that disagrees
``trunk_outlier_scale`` times more; the update weighs the Kalman step by the match's inlier
responsibility and collapses the two hypotheses to one Gaussian by their moments, so a match
whose nature is in doubt widens the pose instead of pulling it with full confidence (a
filter cannot revisit a decision, as the smoother does). A match whose innovation lies beyond
``gate_sigma`` (Mahalanobis) is rejected; ``reinit_after`` confident matches rejected in a row
restart it from them (the localiser has changed its mind). How far the odometry wanders between
trees is the vehicle's and not known in advance, so the online pose is a bank of such filters,
their per-metre random walks scaled by ``process_noise_scales``, mixed at each keyframe by the
likelihood of their innovations so far (multiple-model adaptive estimation).

Offline (smoothing, all the data): the same factors over all keyframes solved jointly, a pose
graph. Its initial guess is a backward filter started where the forward filter of the smoothed
matches ends (a wrong start of the forward filter does not seed it). The solver is
Levenberg-Marquardt with an analytic sparse Jacobian and a Cauchy loss on the whitened tree
residuals (by iterative reweighting; trunk errors are heavy-tailed: a trunk hidden by weeds or
a merged pair is metres off), the odometry residuals plain least squares. Every factor touches
one keyframe or two neighbours, so the normal equations are block tridiagonal and each step is
one banded Cholesky solve (:func:`scipy.linalg.solveh_banded`), exact and O(K). (The sparse
solver of :func:`scipy.optimize.least_squares`, LSMR, was tried first: on these long chains it
did not converge in 100 evaluations.) Matches farther than ``outlier_sigma`` from the solution
are left out and the problem solved again. The covariance of each keyframe is the marginal of
the inverse Gauss-Newton Hessian, by a block-tridiagonal recursion (O(K)).

``std_m`` = sqrt(var_x + var_y) of the position: about 63-68% of the true errors fall within it
if the model is right (63% for an isotropic Gaussian, 68% for a one-dimensional one).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray
from scipy import sparse
from scipy.linalg import solveh_banded

from treeloc.alignment import DriftingSimilarity, Interpolation, Similarity2D, fit_similarity
from treeloc.config import Mode, PoseConfig

if TYPE_CHECKING:
    from treeloc.localise import Matches
    from treeloc.pipeline import SurveyTrees
    from treeloc.treemap import TreeMap

__all__ = [
    "POSES_COLUMNS",
    "PoseEstimate",
    "Poses",
    "block_tridiagonal_marginals",
    "estimate_poses",
    "platform_poses",
    "tree_ready_times",
]

#: the columns of POSES.csv, in file order
POSES_COLUMNS = ("time", "x", "y", "yaw", "std_m", "std_x", "std_y", "std_yaw")

_N = 4  # state per keyframe: px, py, theta, lambda
_INIT_POSITION_SIGMA_M = 10.0  # prior of the first pose around the similarity fit (uninformative)
_INIT_THETA_SIGMA_RAD = 0.3
_FLOOR_VAR = 1e-10
#: fewer matches than this: the configured trunk noise is kept (not rescaled to the residuals)
_MIN_TREES_FOR_NOISE = 20
#: bounds of the factor by which a survey's own residuals rescale the configured trunk noise
_NOISE_FACTOR_RANGE = (0.25, 2.0)


@dataclass(frozen=True)
class Poses:
    """Vehicle poses in the map's frame, at (a subset of) the query trajectory's times.

    Attributes
    ----------
    time : (P,) float64
        Trajectory times (s) that have a pose, increasing.
    x, y : (P,) float64
        Position of the trajectory's body in the map's frame (m).
    yaw : (P,) float64
        Heading (rad, counter-clockwise from the map's +x), wrapped to (-pi, pi].
    std_m : (P,) float64
        ``sqrt(std_x^2 + std_y^2)``: the 1-sigma position uncertainty (m).
    std_x, std_y : (P,) float64
        1-sigma of x and y (m).
    std_yaw : (P,) float64
        1-sigma of yaw (rad).
    mode : Mode
        ONLINE (filtered) or OFFLINE (smoothed).
    """

    time: NDArray[np.float64]
    x: NDArray[np.float64]
    y: NDArray[np.float64]
    yaw: NDArray[np.float64]
    std_m: NDArray[np.float64]
    std_x: NDArray[np.float64]
    std_y: NDArray[np.float64]
    std_yaw: NDArray[np.float64]
    mode: Mode

    def __len__(self) -> int:
        return int(self.time.shape[0])

    def columns(self) -> dict[str, NDArray[np.float64]]:
        """The columns of POSES.csv (:data:`POSES_COLUMNS`)."""
        return {c: getattr(self, c) for c in POSES_COLUMNS}

    @classmethod
    def empty(cls, mode: Mode) -> Poses:
        z = np.zeros(0)
        return cls(z, z, z, z, z, z, z, z, Mode(mode))


@dataclass(frozen=True)
class PoseEstimate:
    """What :func:`estimate_poses` found.

    Attributes
    ----------
    poses : Poses
    transform : DriftingSimilarity or None
        Query frame -> map frame along the survey (absolute coordinates); None when the
        localiser was never confident enough for a pose.
    keyframe_std_m : (K,) float64
        ``std_m`` of each keyframe of ``transform`` (NaN before the first online pose).
    used : (M,) bool
        Per match: it informed the estimate (probable enough, not rejected as an outlier).
    n_restarts : int
        Online: times the filter was restarted from new confident matches.
    """

    poses: Poses
    transform: DriftingSimilarity | None
    keyframe_std_m: NDArray[np.float64]
    used: NDArray[np.bool_]
    n_restarts: int = 0


def tree_ready_times(query: SurveyTrees) -> NDArray[np.float64]:
    """(K,) time (s) of the last point of each tree of a mapped survey: when it can be used live.

    Parameters
    ----------
    query : SurveyTrees
        :func:`treeloc.pipeline.map_survey`'s result; its trees in (pass, index) order.
    """
    trees = query.trees
    out = np.array(trees.time, dtype=np.float64, copy=True)
    gps = query.survey.gps_time
    for p in query.passes:
        sel = np.flatnonzero(trees.row_id == p.row.row_id)
        if sel.size == 0 or p.point_slice.size == 0:
            continue
        order = np.argsort(p.point_slice, kind="stable")
        sl = p.point_slice[order]
        t = gps[p.point_index[order]]
        lo = np.searchsorted(sl, trees.slice_start[sel], side="left")
        hi = np.searchsorted(sl, trees.slice_stop[sel], side="left")
        for i, a, b in zip(sel, lo, hi, strict=True):
            if b > a:
                out[i] = float(t[a:b].max())
    return np.maximum(out, trees.time)


# --- the model ---------------------------------------------------------------------------------


def _rot(theta: float) -> NDArray[np.float64]:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]])


@dataclass
class _Problem:
    """Keyframes, motion and matched trees, relative to a query and a map reference point."""

    kf_index: NDArray[np.int64]  # (K,) trajectory index of each keyframe
    kf_time: NDArray[np.float64]
    q: NDArray[np.float64]  # (K, 2) query-frame keyframe positions (relative)
    dq: NDArray[np.float64]  # (K-1, 2)
    phi: NDArray[np.float64]  # (K-1,) query-frame direction of travel of each edge (rad)
    var: NDArray[np.float64]  # (K-1, 4) random-walk variances: along, across, theta, lambda
    var_travel: NDArray[np.float64]  # (K-1, 4) their share per metre travelled (not turned)
    tree_k: NDArray[np.int64]  # (J,) keyframe each tree is seen at
    lever: NDArray[np.float64]  # (J, 2) query trunk - keyframe position
    m: NDArray[np.float64]  # (J, 2) map trunk (relative)
    whiten: NDArray[np.float64]  # (J, 2, 2) W with W^T W = information of the pair
    cov: NDArray[np.float64]  # (J, 2, 2) pair covariance C_j / w_j
    tree_ready_k: NDArray[np.int64]  # (J,) first keyframe the tree may be used at
    confident: NDArray[np.bool_]  # (J,)
    s_tree: NDArray[np.float64]  # (J,) distance travelled at the tree (m)
    s_kf: NDArray[np.float64]  # (K,)
    tree_q: NDArray[np.float64]  # (J, 2) query trunks (relative)
    heading_kf: NDArray[np.float64]  # (K,) mean query yaw over the last metres (causal)
    heading_spread_kf: NDArray[np.float64]  # (K,) circular std of the yaw there (rad)
    along: NDArray[np.float64]  # (J,) map direction of travel of the map pass at the tree
    side: NDArray[np.float64]  # (J,) +1 tree left of that travel, -1 right, 0 unknown
    probability: NDArray[np.float64]  # (J,) posterior of each match

    @property
    def n_kf(self) -> int:
        return int(self.kf_index.size)

    def predict(
        self, x: NDArray, P: NDArray, k: int, backward: bool = False
    ) -> tuple[NDArray, NDArray]:
        """Keyframe k -> k + 1 by odometry (``backward``: k + 1 -> k)."""
        es = np.exp(x[3])
        c, s = np.cos(x[2]), np.sin(x[2])
        dq = self.dq[k]
        d = es * np.array([c * dq[0] - s * dq[1], s * dq[0] + c * dq[1]])
        if backward:
            d = -d
        xn = x.copy()
        xn[:2] = x[:2] + d
        f = np.eye(_N)
        f[:2, 2] = (-d[1], d[0])
        f[:2, 3] = d
        q = np.zeros((_N, _N))
        r = _rot(x[2] + self.phi[k])
        q[:2, :2] = r @ np.diag(self.var[k, :2]) @ r.T
        q[2, 2], q[3, 3] = self.var[k, 2], self.var[k, 3]
        return xn, f @ P @ f.T + q

    def observe(self, x: NDArray, lever: NDArray) -> tuple[NDArray, NDArray]:
        """Predicted map trunk (2,) and its Jacobian (2, 4) for a query lever (2,)."""
        es = np.exp(x[3])
        c, s = np.cos(x[2]), np.sin(x[2])
        rv = es * np.array([c * lever[0] - s * lever[1], s * lever[0] + c * lever[1]])
        h = np.zeros((2, _N))
        h[:, :2] = np.eye(2)
        h[:, 2] = (-rv[1], rv[0])
        h[:, 3] = rv
        return x[:2] + rv, h


def _keyframes(
    t: NDArray, q: NDArray, yaw: NDArray, extra: NDArray, cfg: PoseConfig
) -> tuple[NDArray[np.int64], NDArray, NDArray]:
    """Trajectory indices of the keyframes, and the distance travelled / turned per sample."""
    step = np.hypot(*np.diff(q, axis=0).T) if len(q) > 1 else np.zeros(0)
    s = np.concatenate([[0.0], np.cumsum(step)])
    # net (signed, unwrapped) heading: sample-to-sample jitter neither makes keyframes nor
    # counts as turning
    a = np.unwrap(yaw) - yaw[0]
    ks = np.floor(s / cfg.keyframe_spacing_m)
    ka = np.floor(a / cfg.keyframe_turn_rad)
    base = np.flatnonzero((np.diff(ks) != 0) | (np.diff(ka) != 0)) + 1
    idx = np.unique(np.concatenate([[0, len(t) - 1], base, extra]).astype(np.int64))
    return idx, s, a


def _causal_heading(
    s: NDArray, yaw: NDArray, at: NDArray, window_m: float
) -> tuple[NDArray, NDArray]:
    """Circular mean of the yaw over the last ``window_m`` travelled before samples ``at``, and
    its circular standard deviation there (rad): how much the vehicle weaved about it."""
    cs = np.concatenate([[0.0], np.cumsum(np.cos(yaw))])
    sn = np.concatenate([[0.0], np.cumsum(np.sin(yaw))])
    lo = np.searchsorted(s, s[at] - window_m, side="left")
    hi = at + 1
    c, sn_w = cs[hi] - cs[lo], sn[hi] - sn[lo]
    resultant = np.clip(np.hypot(c, sn_w) / (hi - lo), 1e-12, 1.0)
    return np.arctan2(sn_w, c), np.sqrt(-2.0 * np.log(resultant))


def _problem(
    traj_time: NDArray,
    traj_q: NDArray,
    traj_yaw: NDArray,
    tree_q: NDArray,
    tree_m: NDArray,
    along: NDArray,
    side: NDArray,
    w: NDArray,
    attach_time: NDArray,
    ready_time: NDArray,
    cfg: PoseConfig,
) -> tuple[_Problem, NDArray, NDArray]:
    """Build the keyframes and factors; also the per-sample travelled and turned distances."""
    n = traj_time.size
    attach = np.clip(np.searchsorted(traj_time, attach_time, side="left"), 0, n - 1)
    # nearest trajectory sample to the attach time (offline: the tree's mean time)
    prev = np.clip(attach - 1, 0, n - 1)
    closer = np.abs(traj_time[prev] - attach_time) < np.abs(traj_time[attach] - attach_time)
    attach = np.where(closer, prev, attach)
    ready = np.clip(np.searchsorted(traj_time, ready_time, side="left"), 0, n - 1)
    kf, s, a = _keyframes(traj_time, traj_q, traj_yaw, np.concatenate([attach, ready]), cfg)
    q = traj_q[kf]
    d = np.diff(s[kf])
    turned = np.abs(np.diff(a[kf]))
    dq = np.diff(q, axis=0)
    # direction of travel (either sense); the body's heading where the vehicle barely moved
    phi = np.where(
        np.hypot(dq[:, 0], dq[:, 1]) > 1e-3, np.arctan2(dq[:, 1], dq[:, 0]), traj_yaw[kf[:-1]]
    )
    var_travel = np.column_stack(
        [
            cfg.odometry_along_sigma_m_per_sqrt_m**2 * d,
            cfg.odometry_across_sigma_m_per_sqrt_m**2 * d,
            cfg.odometry_heading_sigma_rad_per_sqrt_m**2 * d,
            cfg.odometry_scale_sigma_per_sqrt_m**2 * d,
        ]
    )
    var_turn = np.column_stack(
        [
            np.zeros_like(d),
            np.zeros_like(d),
            cfg.odometry_turn_sigma_rad_per_sqrt_rad**2 * turned,
            cfg.odometry_turn_scale_sigma_per_sqrt_rad**2 * turned,
        ]
    )
    var = var_travel + var_turn + _FLOOR_VAR
    tree_k = np.searchsorted(kf, attach)
    ready_k = np.searchsorted(kf, ready)
    c, sn = np.cos(along), np.sin(along)
    rot_t = np.stack([np.stack([c, sn], -1), np.stack([-sn, c], -1)], -2)  # R(-phi)
    sig = np.array([cfg.tree_along_sigma_m, cfg.tree_lateral_sigma_m])
    whiten = np.sqrt(w)[:, None, None] * (rot_t / sig[None, :, None])
    cov = (
        np.linalg.inv(np.einsum("jki,jkl->jil", whiten, whiten)) if w.size else np.zeros((0, 2, 2))
    )
    heading_kf, heading_spread_kf = _causal_heading(s, traj_yaw, kf, cfg.init_heading_window_m)
    prob = _Problem(
        kf_index=kf,
        kf_time=traj_time[kf],
        q=q,
        dq=dq,
        phi=phi,
        var=var,
        var_travel=var_travel,
        tree_k=tree_k.astype(np.int64),
        lever=tree_q - q[tree_k],
        m=tree_m,
        whiten=whiten,
        cov=cov,
        tree_ready_k=ready_k.astype(np.int64),
        confident=w >= cfg.confident_probability,
        s_tree=np.interp(attach_time, traj_time, s),
        s_kf=s[kf],
        tree_q=tree_q,
        heading_kf=heading_kf,
        heading_spread_kf=heading_spread_kf,
        along=along,
        side=side,
        probability=w,
    )
    return prob, s, a


# --- online: the filter ------------------------------------------------------------------------


def _init_state(
    pb: _Problem, cand: NDArray[np.int64], k: int, cfg: PoseConfig, single_ok: bool = True
) -> tuple[NDArray, NDArray, NDArray[np.int64]] | None:
    """A first state at keyframe k from confident matches ``cand`` (or None if they disagree).

    Two or more matches spanning ``init_min_span_m``: a robust rigid fit of them. Otherwise,
    when the map's row geometry is known, the latest match alone: its position, and the rotation
    that turns the query's heading (over the last metres) onto the map row's direction, in the
    sense that puts the tree on the same side of the vehicle in both frames.
    """
    if cand.size == 0:
        return None
    tq = pb.tree_q[cand]
    span = np.max(np.linalg.norm(tq[:, None] - tq[None], axis=-1))
    theta_sigma = _INIT_THETA_SIGMA_RAD
    if cand.size >= max(2, cfg.init_min_trees) and span >= cfg.init_min_span_m:
        try:
            fit = fit_similarity(
                tq, pb.m[cand], with_scale=False, huber_m=cfg.robust_sigma * cfg.tree_along_sigma_m
            )
        except ValueError:
            return None
        theta = fit.theta
        keep = cand
    elif single_ok and cfg.init_min_trees <= 1 and pb.side[cand[-1]] != 0:
        j = int(cand[-1])
        keep = cand[-1:]
        heading = pb.heading_kf[k]
        lever = pb.tree_q[j] - pb.q[k]
        side_q = np.sign(np.cos(heading) * lever[1] - np.sin(heading) * lever[0])
        theta = pb.along[j] - heading + (0.0 if side_q == pb.side[j] else np.pi)
        # the row's direction against the mean heading of a vehicle that weaves: the mean of a
        # few metres is off by about as much as the yaw spreads there
        theta_sigma = float(np.hypot(cfg.init_heading_sigma_rad, pb.heading_spread_kf[k]))
        fit = Similarity2D(1.0, theta, pb.m[j] - _rot(theta) @ pb.tree_q[j])
    else:
        return None
    qk = pb.q[k]
    x0 = np.array([*fit.apply(qk[None])[0], theta, 0.0])
    p0 = np.diag(
        [
            _INIT_POSITION_SIGMA_M**2,
            _INIT_POSITION_SIGMA_M**2,
            theta_sigma**2,
            cfg.scale_prior_sigma**2,
        ]
    )
    for _ in range(3):
        # iterated EKF of the stacked matches around the fit (levers relative to keyframe k)
        levers = pb.tree_q[keep] - qk
        x = x0.copy()
        for _it in range(3):
            hs, js = zip(*(pb.observe(x, v) for v in levers), strict=True)
            h = np.vstack(js)
            pred = np.concatenate(hs)
            r = sparse.block_diag(list(pb.cov[keep])).toarray()
            s = h @ p0 @ h.T + r
            gain = p0 @ h.T @ np.linalg.inv(s)
            x = x0 + gain @ (pb.m[keep].ravel() - pred - h @ (x0 - x))
        p = (np.eye(_N) - gain @ h) @ p0
        res = np.einsum("jab,jb->ja", pb.whiten[keep], pb.m[keep] - _predict_many(x, levers))
        ok = np.linalg.norm(res, axis=1) <= cfg.gate_sigma
        if ok.all():
            return x, 0.5 * (p + p.T), keep
        keep = keep[ok]
        if keep.size < 2:
            return None
    return None


def _predict_many(x: NDArray, levers: NDArray) -> NDArray:
    return x[:2] + np.exp(x[3]) * levers @ _rot(x[2]).T


@dataclass
class _FilterResult:
    x: NDArray  # (K, 4)
    P: NDArray  # (K, 4, 4)
    valid: NDArray[np.bool_]  # (K,)
    used: NDArray[np.bool_]  # (J,)
    n_restarts: int
    loglik: NDArray  # (K,) log-likelihood of the innovations up to each keyframe


def _scaled_cov(whiten: NDArray, factor: NDArray) -> NDArray:
    """(2, 2) covariance of a trunk pair whose whitening is ``whiten`` (2, 2), with the noise
    along and across the row scaled by ``factor`` (2,)."""
    w = whiten / factor[:, None]
    return np.linalg.inv(w.T @ w)


def _match_evidence(
    nu: NDArray, hph: NDArray, r: NDArray, probability: float, cfg: PoseConfig
) -> tuple[float, float]:
    """A match's inlier responsibility and the log-likelihood of its innovation ``nu`` (2,).

    Two hypotheses: the match is right and its trunk pair agrees within ``r`` (prior
    ``probability * (1 - trunk_outlier_probability)``), or it is an outlier (a wrong match, or
    a trunk estimate metres off: the rest), whose pair disagrees ``trunk_outlier_scale`` times
    more; ``hph`` (2, 2) is the state's share of the innovation covariance. Returns the
    posterior probability of the first hypothesis and ``log p(nu)`` under the mixture of both.
    """
    prior = float(np.clip(probability * (1.0 - cfg.trunk_outlier_probability), 1e-9, 1 - 1e-9))
    s_in = hph + r
    s_out = hph + cfg.trunk_outlier_scale**2 * r
    d_in = float(nu @ np.linalg.solve(s_in, nu))
    d_out = float(nu @ np.linalg.solve(s_out, nu))
    log_in = np.log(prior) - 0.5 * (d_in + np.log(np.linalg.det(s_in))) - np.log(2.0 * np.pi)
    log_out = np.log1p(-prior) - 0.5 * (d_out + np.log(np.linalg.det(s_out))) - np.log(2.0 * np.pi)
    log_p = float(np.logaddexp(log_in, log_out))
    return float(np.exp(log_in - log_p)), log_p


def _mixture_update(
    x: NDArray, P: NDArray, h: NDArray, nu: NDArray, r: NDArray, beta: float
) -> tuple[NDArray, NDArray]:
    """EKF update with a match that is an inlier with probability ``beta`` (else ignored).

    The two hypotheses' posteriors, collapsed to one Gaussian by their first two moments: the
    mean moves by ``beta`` of the Kalman step, the covariance is the mixture of the updated and
    the prior one plus the spread between them, ``beta (1 - beta) (K nu)(K nu)^T`` (a match whose
    nature is in doubt widens the pose instead of pulling it with full confidence).
    """
    s = h @ P @ h.T + r
    gain = P @ h.T @ np.linalg.inv(s)
    step = gain @ nu
    ikh = np.eye(_N) - gain @ h
    p_in = ikh @ P @ ikh.T + gain @ r @ gain.T
    p_mix = beta * p_in + (1.0 - beta) * P + beta * (1.0 - beta) * np.outer(step, step)
    return x + beta * step, 0.5 * (p_mix + p_mix.T)


def _filter(
    pb: _Problem,
    cfg: PoseConfig,
    online: bool,
    backward: bool = False,
    start: tuple[NDArray, NDArray] | None = None,
) -> _FilterResult:
    """EKF over the keyframes (forward, or ``backward`` from ``start`` at the last keyframe).

    Trees enter at ``tree_ready_k`` online, at ``tree_k`` (where they are seen) offline. A
    start from a single match is allowed online only (offline, a start needs two consistent
    matches: coverage comes from the smoother there, robustness first).
    """
    k_all = pb.n_kf
    xs = np.full((k_all, _N), np.nan)
    ps = np.full((k_all, _N, _N), np.nan)
    valid = np.zeros(k_all, dtype=bool)
    used = np.zeros(pb.m.shape[0], dtype=bool)
    enter = pb.tree_ready_k if online else pb.tree_k
    trees_in = np.argsort(enter, kind="stable")
    bounds = np.searchsorted(enter[trees_in], np.arange(k_all + 1))
    x: NDArray | None = None if start is None else start[0].copy()
    P: NDArray = np.eye(_N) if start is None else start[1].copy()
    seen: list[int] = []  # confident trees seen so far (candidates for a (re)start)
    streak: list[int] = []  # consecutive confident matches rejected
    restarts = 0
    # online: the trunk noise of this survey, from the innovations so far (along, across)
    adapt = online and cfg.estimate_tree_noise
    factor = np.ones(2)
    innov: list[NDArray] = []
    explained: list[NDArray] = []
    loglik = np.zeros(k_all)
    total = 0.0
    steps = range(k_all - 1, -1, -1) if backward else range(k_all)
    for n_step, k in enumerate(steps):
        if x is not None and n_step > 0:
            x, P = pb.predict(x, P, k if backward else k - 1, backward)
        new = trees_in[bounds[k] : bounds[k + 1]]
        if backward:
            new = new[::-1]
        if x is None:
            seen.extend(int(j) for j in new if pb.confident[j])
            recent = np.array(
                [j for j in seen if abs(pb.s_tree[j] - pb.s_kf[k]) <= cfg.init_window_m],
                dtype=np.int64,
            )
            got = _init_state(pb, recent, k, cfg, single_ok=online)
            if got is not None:
                x, P, keep = got
                used[keep] = True
        else:
            for j in new:
                lever = pb.tree_q[j] - pb.q[k]
                h_pred, h = pb.observe(x, lever)
                nu = pb.m[j] - h_pred
                # the trunk pair's own noise C (the match posterior enters as the prior
                # probability that the pair is an inlier, not as a wider noise)
                r = (_scaled_cov(pb.whiten[j], factor) if adapt else pb.cov[j]) * pb.probability[j]
                hph = h @ P @ h.T
                d = float(np.sqrt(nu @ np.linalg.solve(hph + r, nu)))
                beta, log_p = _match_evidence(nu, hph, r, float(pb.probability[j]), cfg)
                total += log_p  # a rejected match is evidence too (of an outlier)
                if d > cfg.gate_sigma:
                    if pb.confident[j]:
                        streak.append(int(j))
                    if len(streak) >= cfg.reinit_after:
                        got = _init_state(pb, np.array(streak, dtype=np.int64), k, cfg, online)
                        if got is not None:
                            x, P, keep = got
                            used[keep] = True
                            restarts += 1
                        streak = []
                    continue
                if pb.confident[j]:
                    streak = []
                if adapt and beta >= 0.5:
                    # the innovation in the configured trunk-noise units, and what the state's
                    # own uncertainty explains of it
                    w = pb.whiten[j]
                    innov.append((w @ nu) ** 2)
                    explained.append(np.diag(w @ hph @ w.T))
                    if len(innov) >= _MIN_TREES_FOR_NOISE:
                        # median of a chi-square with 1 dof: 0.455
                        excess = np.median(innov, axis=0) / 0.455 - np.median(explained, axis=0)
                        lo, hi = _NOISE_FACTOR_RANGE
                        factor = np.clip(np.sqrt(np.maximum(excess, lo * lo)), lo, hi)
                x, P = _mixture_update(x, P, h, nu, r, beta)
                used[j] = beta >= 0.5
        if x is not None:
            xs[k], ps[k], valid[k] = x, P, True
        loglik[k] = total
    return _FilterResult(xs, ps, valid, used, restarts, loglik)


def _adaptive_filter(pb: _Problem, cfg: PoseConfig) -> _FilterResult:
    """Online: a bank of filters whose odometry random walks are scaled by
    ``cfg.process_noise_scales``, mixed at each keyframe by the likelihood of their innovations
    up to it (multiple-model adaptive estimation).

    How much the odometry drifts between trees is a property of the vehicle, not known in
    advance; too large a random walk makes the filter follow every trunk (its innovations
    anticorrelated, its ``std_m`` too wide), too small one lags behind the drift. Each filter's
    weight is its prior (even) times the likelihood of the matches so far, so the mixture is
    causal and moves to the walk the survey's own innovations support; the mixture's
    covariance includes the spread of the filters' means.
    """
    scales = cfg.process_noise_scales
    runs = [
        _filter(
            dataclasses.replace(pb, var=pb.var + (float(scale) - 1.0) * pb.var_travel),
            cfg,
            online=True,
        )
        for scale in scales
    ]
    if len(runs) == 1:
        return runs[0]
    valid = np.stack([r.valid for r in runs])  # (M, K)
    ll = np.where(valid, np.stack([r.loglik for r in runs]), -np.inf)
    any_valid: NDArray[np.bool_] = np.asarray(valid.any(axis=0))
    top = np.where(any_valid, ll.max(axis=0), 0.0)
    w_raw = np.where(valid, np.exp(ll - top), 0.0)
    w = w_raw / np.where(any_valid, w_raw.sum(axis=0), 1.0)
    xs = np.stack([np.where(r.valid[:, None], r.x, 0.0) for r in runs])  # (M, K, 4)
    mean = np.einsum("mk,mka->ka", w, xs)
    d = xs - mean[None]
    cov = np.einsum(
        "mk,mkab->kab",
        w,
        np.stack([np.where(r.valid[:, None, None], r.P, 0.0) for r in runs])
        + d[..., :, None] * d[..., None, :],
    )
    best = runs[int(np.argmax(ll[:, -1]))]
    evidence = np.maximum(w_raw.mean(axis=0), 1e-300)
    return _FilterResult(
        np.where(any_valid[:, None], mean, np.nan),
        np.where(any_valid[:, None, None], cov, np.nan),
        any_valid,
        best.used,
        best.n_restarts,
        np.where(any_valid, top + np.log(evidence), 0.0),  # the bank's: the filters' mean
    )


# --- offline: the smoother ---------------------------------------------------------------------


def _scatter(rows0: NDArray, cols0: NDArray, blocks: NDArray) -> tuple[NDArray, NDArray, NDArray]:
    """COO entries of dense blocks (n, a, b) placed at row offsets (n,) and column offsets (n,)."""
    n, a, b = blocks.shape
    r = rows0[:, None, None] + np.arange(a)[None, :, None]
    c = cols0[:, None, None] + np.arange(b)[None, None, :]
    return (
        np.broadcast_to(r, blocks.shape).ravel(),
        np.broadcast_to(c, blocks.shape).ravel(),
        blocks.ravel(),
    )


def _residuals(pb: _Problem, trees: NDArray[np.int64], sigma_l0: float):  # type: ignore[no-untyped-def]
    """Residual function and analytic sparse Jacobian of the pose graph over all keyframes.

    Rows: per edge the odometry residual (along, across, theta, lambda) whitened in the
    direction of travel; the prior of the first log scale; per tree its whitened residual.
    """
    k_all = pb.n_kf
    sd = np.sqrt(pb.var)  # (K-1, 4)
    cp, sp = np.cos(pb.phi), np.sin(pb.phi)
    # A_k = diag(1/sd_along, 1/sd_across) R(-phi_k)
    a_mat = np.stack([np.stack([cp, sp], -1), np.stack([-sp, cp], -1)], -2) / sd[:, :2, None]
    wt = pb.whiten[trees]
    lev = pb.lever[trees]
    kt = pb.tree_k[trees]
    mt = pb.m[trees]
    n_odo = _N * (k_all - 1)
    n_res = n_odo + 1 + 2 * trees.size
    edges = np.arange(k_all - 1)

    def parts(flat: NDArray) -> tuple[NDArray, NDArray, NDArray]:
        x = flat.reshape(k_all, _N)
        c, s = np.cos(x[:-1, 2]), np.sin(x[:-1, 2])
        u = x[1:, :2] - x[:-1, :2]
        # the map-frame step taken back into the query frame, minus the odometry step
        back = np.column_stack([c * u[:, 0] + s * u[:, 1], -s * u[:, 0] + c * u[:, 1]])
        return x, u, back - np.exp(x[:-1, 3])[:, None] * pb.dq

    def tree_pred(x: NDArray) -> tuple[NDArray, NDArray]:
        xt = x[kt]
        et = np.exp(xt[:, 3])
        ct, st = np.cos(xt[:, 2]), np.sin(xt[:, 2])
        v = et[:, None] * np.column_stack(
            [ct * lev[:, 0] - st * lev[:, 1], st * lev[:, 0] + ct * lev[:, 1]]
        )
        return xt[:, :2] + v, v

    def fun(flat: NDArray) -> NDArray:
        x, _u, e = parts(flat)
        odo = np.column_stack(
            [
                np.einsum("kab,kb->ka", a_mat, e),
                np.diff(x[:, 2]) / sd[:, 2],
                np.diff(x[:, 3]) / sd[:, 3],
            ]
        )
        h, _v = tree_pred(x)
        rt = np.einsum("jab,jb->ja", wt, h - mt)
        return np.concatenate([odo.ravel(), [x[0, 3] / sigma_l0], rt.ravel()])

    def jac(flat: NDArray) -> sparse.csr_matrix:
        x, u, _e = parts(flat)
        c, s = np.cos(x[:-1, 2]), np.sin(x[:-1, 2])
        r_back = np.stack([np.stack([c, s], -1), np.stack([-s, c], -1)], -2)  # R(-theta_k)
        d_back = np.column_stack([-s * u[:, 0] + c * u[:, 1], -c * u[:, 0] - s * u[:, 1]])
        nxt = np.zeros((k_all - 1, _N, _N))  # d r_k / d x_{k+1}
        cur = np.zeros((k_all - 1, _N, _N))  # d r_k / d x_k
        ar = np.einsum("kab,kbc->kac", a_mat, r_back)
        nxt[:, :2, :2] = ar
        cur[:, :2, :2] = -ar
        cur[:, :2, 2] = np.einsum("kab,kb->ka", a_mat, d_back)
        cur[:, :2, 3] = -np.einsum("kab,kb->ka", a_mat, np.exp(x[:-1, 3])[:, None] * pb.dq)
        nxt[:, 2, 2], cur[:, 2, 2] = 1.0 / sd[:, 2], -1.0 / sd[:, 2]
        nxt[:, 3, 3], cur[:, 3, 3] = 1.0 / sd[:, 3], -1.0 / sd[:, 3]
        _h, v = tree_pred(x)
        dh = np.zeros((trees.size, 2, _N))
        dh[:, 0, 0] = dh[:, 1, 1] = 1.0
        dh[:, 0, 2], dh[:, 1, 2] = -v[:, 1], v[:, 0]
        dh[:, :, 3] = v
        jt = np.einsum("jab,jbc->jac", wt, dh)
        parts_coo = [
            _scatter(_N * edges, _N * (edges + 1), nxt),
            _scatter(_N * edges, _N * edges, cur),
            (np.array([n_odo]), np.array([3]), np.array([1.0 / sigma_l0])),
            _scatter(n_odo + 1 + 2 * np.arange(trees.size), _N * kt, jt),
        ]
        rows, cols, vals = (np.concatenate(z) for z in zip(*parts_coo, strict=True))
        return sparse.csr_matrix((vals, (rows, cols)), shape=(n_res, _N * k_all))

    return fun, jac


def block_tridiagonal_marginals(info: sparse.spmatrix, block: int) -> NDArray[np.float64]:
    """Diagonal blocks of the inverse of a symmetric positive definite block-tridiagonal matrix.

    Parameters
    ----------
    info : (K*b, K*b) sparse
        The matrix (e.g. a Gauss-Newton information matrix ``J^T J`` of a chain); entries
        outside the block tridiagonal band are ignored.
    block : int
        ``b``, the block size.

    Returns
    -------
    (K, b, b) float64
        ``inv(info)[k*b:(k+1)*b, k*b:(k+1)*b]`` for every k, by the forward (Schur complement)
        and backward (Rauch-Tung-Striebel) recursions, O(K b^3).
    """
    a = sparse.csr_matrix(info)
    n = a.shape[0] // block
    ii, jj = np.meshgrid(np.arange(block), np.arange(block), indexing="ij")
    k = np.arange(n)[:, None, None]
    diag = np.asarray(a[(k * block + ii).ravel(), (k * block + jj).ravel()]).reshape(
        n, block, block
    )
    k1 = np.arange(max(n - 1, 0))[:, None, None]
    off = np.asarray(a[(k1 * block + ii).ravel(), ((k1 + 1) * block + jj).ravel()]).reshape(
        -1, block, block
    )
    s_inv = np.empty((n, block, block))
    s = diag[0]
    s_inv[0] = np.linalg.inv(s)
    for i in range(1, n):
        s = diag[i] - off[i - 1].T @ s_inv[i - 1] @ off[i - 1]
        s_inv[i] = np.linalg.inv(s)
    out = np.empty_like(s_inv)
    out[-1] = s_inv[-1]
    for i in range(n - 2, -1, -1):
        g = s_inv[i] @ off[i]
        out[i] = s_inv[i] + g @ out[i + 1] @ g.T
    return 0.5 * (out + np.swapaxes(out, 1, 2))


def _back_propagate(pb: _Problem, x: NDArray, first: int) -> NDArray:
    """States before keyframe ``first`` carried back from it by odometry."""
    x = x.copy()
    for k in range(first - 1, -1, -1):
        nxt = x[k + 1]
        x[k] = nxt
        x[k, :2] = nxt[:2] - np.exp(nxt[3]) * _rot(nxt[2]) @ pb.dq[k]
    return x


def _banded(a: sparse.spmatrix, bandwidth: int) -> NDArray[np.float64]:
    """Upper banded storage of a symmetric sparse matrix (for
    :func:`scipy.linalg.solveh_banded`)."""
    a = sparse.csr_matrix(a)
    n = a.shape[0]
    ab = np.zeros((bandwidth + 1, n))
    for k in range(bandwidth + 1):
        ab[bandwidth - k, k:] = a.diagonal(k)
    return ab


def _solve_graph(
    pb: _Problem, x0: NDArray, trees: NDArray[np.int64], cfg: PoseConfig, max_iterations: int = 50
) -> tuple[NDArray, NDArray, NDArray]:
    """Levenberg-Marquardt on the pose graph, Cauchy loss on the tree residuals (by IRLS).

    Every factor touches one keyframe or two neighbours, so the normal equations are block
    tridiagonal: each step is one banded Cholesky solve (exact, O(K)). Returns the states
    (K, 4), their marginal covariances (K, 4, 4) and the robust weight of each tree (J,).
    """
    fun, jac = _residuals(pb, trees, cfg.scale_prior_sigma)
    n_fixed = _N * (pb.n_kf - 1) + 1  # odometry and prior rows: plain least squares
    c2 = cfg.robust_sigma**2

    def weights_cost(r: NDArray) -> tuple[NDArray, float]:
        z = r[n_fixed:] ** 2 / c2
        w = np.ones(r.size)
        w[n_fixed:] = 1.0 / (1.0 + z)
        return w, float(np.sum(r[:n_fixed] ** 2) + c2 * np.sum(np.log1p(z)))

    x = x0.ravel().copy()
    r = fun(x)
    w, cost = weights_cost(r)
    mu = 1e-8
    bw = 2 * _N - 1
    for _ in range(max_iterations):
        j = jac(x)
        jw = sparse.diags(w) @ j
        a = (j.T @ jw).tocsr()
        g = jw.T @ r
        ab = _banded(a, bw)
        while True:
            damped = ab.copy()
            damped[bw] += mu * np.maximum(ab[bw], 1e-12)
            step = -solveh_banded(damped, g)
            x_new = x + step
            r_new = fun(x_new)
            w_new, cost_new = weights_cost(r_new)
            if cost_new <= cost or mu > 1e6:
                break
            mu *= 10.0
        if cost_new > cost:
            break
        converged = cost - cost_new <= 1e-10 * max(cost, 1.0) and np.abs(step).max() < 1e-7
        x, r, w, cost = x_new, r_new, w_new, cost_new
        mu = max(mu / 10.0, 1e-12)
        if converged:
            break
    j = jac(x)
    info = j.T @ (sparse.diags(w) @ j)
    cov = block_tridiagonal_marginals(info, _N)
    tree_w = w[n_fixed:].reshape(-1, 2).min(axis=1) if trees.size else np.zeros(0)
    return x.reshape(pb.n_kf, _N), cov, tree_w


def _whitened(pb: _Problem, x: NDArray, trees: NDArray[np.int64]) -> NDArray:
    """(J,) norm of each tree's whitened residual at states x (K, 4)."""
    xt = x[pb.tree_k[trees]]
    lev = pb.lever[trees]
    h = xt[:, :2] + np.exp(xt[:, 3])[:, None] * np.column_stack(
        [
            np.cos(xt[:, 2]) * lev[:, 0] - np.sin(xt[:, 2]) * lev[:, 1],
            np.sin(xt[:, 2]) * lev[:, 0] + np.cos(xt[:, 2]) * lev[:, 1],
        ]
    )
    return np.linalg.norm(np.einsum("jab,jb->ja", pb.whiten[trees], h - pb.m[trees]), axis=1)


def _smooth(
    pb: _Problem, fr: _FilterResult, candidates: NDArray[np.int64], cfg: PoseConfig
) -> tuple[NDArray, NDArray, NDArray[np.bool_]] | None:
    """The offline solution, started from a backward filter that starts where the forward one
    ends (so a wrong start of the forward filter does not seed the smoother)."""
    back = _filter(pb, cfg, online=False, backward=True, start=(fr.x[-1], fr.P[-1]))
    first = int(np.argmax(back.valid))
    x = _back_propagate(pb, np.where(back.valid[:, None], back.x, 0.0), first)
    trees = np.zeros(0, dtype=np.int64)
    cov = np.zeros((pb.n_kf, _N, _N))
    for _ in range(4):
        keep = candidates[_whitened(pb, x, candidates) <= cfg.outlier_sigma]
        if keep.size < 2 or (trees.size and np.array_equal(keep, trees)):
            break
        trees = keep
        x, cov, _w = _solve_graph(pb, x, trees, cfg)
    if trees.size < 2:
        return None
    if cfg.estimate_tree_noise and trees.size >= _MIN_TREES_FOR_NOISE:
        # the trunk noise of this survey: robust scale of the leverage-corrected whitened
        # residuals, along and across the rows, then solved again with it
        factor = _noise_factor(pb, x, cov, trees)
        pb = dataclasses.replace(
            pb, whiten=pb.whiten / factor[None, :, None], cov=pb.cov * np.outer(factor, factor)
        )
        x, cov, _w = _solve_graph(pb, x, trees, cfg)
    used = np.zeros(pb.m.shape[0], dtype=bool)
    used[trees] = True
    return x, cov, used


def _noise_factor(pb: _Problem, x: NDArray, cov: NDArray, trees: NDArray[np.int64]) -> NDArray:
    """(2,) ratio of the measured to the assumed trunk noise, along and across the rows.

    Whitened residuals ``r`` of the trees at the solution shrink by the fit: ``var(r_c) = 1 -
    h_c`` for a component of leverage ``h_c = (J Sigma J^T)_cc``. The ratio is the robust scale
    (1.4826 MAD) of ``r_c / sqrt(1 - h_c)``, clipped to [1/2, 2] (a survey is one sample).
    """
    xt = x[pb.tree_k[trees]]
    lev = pb.lever[trees]
    es = np.exp(xt[:, 3])
    c, sn = np.cos(xt[:, 2]), np.sin(xt[:, 2])
    v = es[:, None] * np.column_stack(
        [c * lev[:, 0] - sn * lev[:, 1], sn * lev[:, 0] + c * lev[:, 1]]
    )
    w = pb.whiten[trees]
    r = np.einsum("jab,jb->ja", w, xt[:, :2] + v - pb.m[trees])
    dh = np.zeros((trees.size, 2, _N))
    dh[:, 0, 0] = dh[:, 1, 1] = 1.0
    dh[:, 0, 2], dh[:, 1, 2] = -v[:, 1], v[:, 0]
    dh[:, :, 3] = v
    jt = np.einsum("jab,jbc->jac", w, dh)
    h = np.einsum("jab,jbc,jac->ja", jt, cov[pb.tree_k[trees]], jt)
    scaled = np.abs(r) / np.sqrt(np.clip(1.0 - h, 0.05, 1.0))
    return np.clip(1.4826 * np.median(scaled, axis=0), *_NOISE_FACTOR_RANGE)


# --- poses at the trajectory's times -----------------------------------------------------------


def _sample_poses(
    pb: _Problem,
    x: NDArray,
    cov: NDArray,
    valid: NDArray[np.bool_],
    traj_time: NDArray,
    traj_q: NDArray,
    traj_yaw: NDArray,
    s: NDArray,
    a: NDArray,
    transform: DriftingSimilarity,
    online: bool,
    cfg: PoseConfig,
) -> Poses:
    k0, k1, frac = transform.keyframes(traj_time)
    # the keyframe whose covariance is carried to the sample: the last one (filtered) or the
    # nearest one (smoothed)
    kn = k0 if online else np.where(frac > 0.5, k1, k0)
    ok = valid[kn].copy()
    v = traj_q - pb.q[kn]
    es = np.exp(x[kn, 3])
    c, sn = np.cos(x[kn, 2]), np.sin(x[kn, 2])
    vx = es * (c * v[:, 0] - sn * v[:, 1])
    vy = es * (sn * v[:, 0] + c * v[:, 1])
    g = np.zeros((traj_time.size, 2, _N))
    g[:, 0, 0] = g[:, 1, 1] = 1.0
    g[:, 0, 2], g[:, 1, 2] = -vy, vx
    g[:, 0, 3], g[:, 1, 3] = vx, vy
    ckn = np.nan_to_num(cov[kn])
    pos_cov = np.einsum("nab,nbc,ndc->nad", g, ckn, g)
    ds = np.abs(s - s[pb.kf_index[kn]])
    da = np.abs(a - a[pb.kf_index[kn]])
    rot = np.stack(
        [
            np.stack([np.cos(x[kn, 2] + traj_yaw), -np.sin(x[kn, 2] + traj_yaw)], -1),
            np.stack([np.sin(x[kn, 2] + traj_yaw), np.cos(x[kn, 2] + traj_yaw)], -1),
        ],
        -2,
    )
    odo = np.array(
        [cfg.odometry_along_sigma_m_per_sqrt_m**2, cfg.odometry_across_sigma_m_per_sqrt_m**2]
    )
    pos_cov = pos_cov + np.einsum("nab,b,ncb->nac", rot, odo, rot) * ds[:, None, None]
    pos_var = pos_cov[:, [0, 1], [0, 1]]
    yaw_var = (
        ckn[:, 2, 2]
        + cfg.odometry_heading_sigma_rad_per_sqrt_m**2 * ds
        + cfg.odometry_turn_sigma_rad_per_sqrt_rad**2 * da
    )
    std_xy = np.sqrt(np.maximum(pos_var, 0.0))
    std_m = np.hypot(std_xy[:, 0], std_xy[:, 1])
    ok &= np.isfinite(std_m) & (std_m <= cfg.max_std_m)
    xy = transform.apply(traj_q[ok], traj_time[ok])
    yaw = transform.apply_yaw(traj_yaw[ok], traj_time[ok])
    return Poses(
        time=traj_time[ok],
        x=xy[:, 0],
        y=xy[:, 1],
        yaw=yaw,
        std_m=std_m[ok],
        std_x=std_xy[ok, 0],
        std_y=std_xy[ok, 1],
        std_yaw=np.sqrt(yaw_var[ok]),
        mode=Mode.ONLINE if online else Mode.OFFLINE,
    )


def estimate_poses(
    traj_time: NDArray[np.float64],
    traj_xy: NDArray[np.float64],
    traj_yaw: NDArray[np.float64],
    tree_xy: NDArray[np.float64],
    map_xy: NDArray[np.float64],
    along_rad: NDArray[np.float64],
    map_side: NDArray[np.float64] | None,
    probability: NDArray[np.float64],
    tree_time: NDArray[np.float64],
    mode: Mode,
    ready_time: NDArray[np.float64] | None = None,
    cfg: PoseConfig | None = None,
) -> PoseEstimate:
    """Poses of a query trajectory in the map's frame from its matched trees (module docstring).

    Parameters
    ----------
    traj_time : (M,) float64
        Trajectory times (s), strictly increasing.
    traj_xy : (M, 2) float64
        Query-frame positions of the trajectory's body (m).
    traj_yaw : (M,) float64
        Query-frame headings (rad).
    tree_xy : (J,) float64
        Query-frame trunk positions of the observed trees (m), in observation order.
    map_xy : (J, 2) float64
        Map-frame trunk positions of the map trees they are matched to (m).
    along_rad : (J,) float64
        Map-frame direction of the map row at each matched tree (rad): the direction of travel
        of the map pass that saw it.
    map_side : (J,) float64 or None
        Side of that direction of travel the map tree lies on (+1 left, -1 right, 0 unknown);
        with it a single confident match can give the first pose.
    probability : (J,) float64
        Posterior of each match (filtered online, smoothed offline).
    tree_time : (J,) float64
        Mean time of each tree's points (s): where it is seen from.
    mode : Mode
        ONLINE: filtered poses, each from the data up to its time; OFFLINE: smoothed.
    ready_time : (J,) float64, optional
        Online: time each match becomes usable (its tree's last point); default ``tree_time``.
    cfg : PoseConfig, optional

    Returns
    -------
    PoseEstimate
        Poses at the trajectory times that have one (none before the localiser is confident
        online; none less certain than ``cfg.max_std_m``).
    """
    cfg = cfg or PoseConfig.model_validate({})
    mode = Mode(mode)
    online = mode is Mode.ONLINE
    traj_time = np.asarray(traj_time, dtype=np.float64).ravel()
    traj_xy = np.asarray(traj_xy, dtype=np.float64).reshape(-1, 2)
    traj_yaw = np.asarray(traj_yaw, dtype=np.float64).ravel()
    tree_xy = np.asarray(tree_xy, dtype=np.float64).reshape(-1, 2)
    map_xy = np.asarray(map_xy, dtype=np.float64).reshape(-1, 2)
    prob = np.asarray(probability, dtype=np.float64).ravel()
    tree_time = np.asarray(tree_time, dtype=np.float64).ravel()
    ready = tree_time if ready_time is None else np.asarray(ready_time, dtype=np.float64).ravel()
    along = np.asarray(along_rad, dtype=np.float64).ravel()
    n_trees = tree_xy.shape[0]
    side = np.zeros(n_trees) if map_side is None else np.asarray(map_side, np.float64).ravel()
    if not (
        map_xy.shape[0]
        == prob.size
        == tree_time.size
        == ready.size
        == along.size
        == side.size
        == n_trees
    ):
        raise ValueError("tree arrays must all have one entry per observed tree")
    if traj_xy.shape[0] != traj_time.size or traj_yaw.size != traj_time.size:
        raise ValueError("trajectory arrays must have one entry per time")
    nothing = PoseEstimate(Poses.empty(mode), None, np.zeros(0), np.zeros(n_trees, dtype=bool))
    # usable matches: probable enough, seen while the trajectory runs (online: and usable by
    # its end)
    inside = (tree_time >= traj_time[0]) & (tree_time <= traj_time[-1]) & (ready <= traj_time[-1])
    finite = np.isfinite(tree_xy).all(axis=1) & np.isfinite(map_xy).all(axis=1)
    sel = np.flatnonzero((prob >= cfg.min_probability) & inside & finite)
    if traj_time.size < 2:
        sel = sel[:0]
    if sel.size < cfg.init_min_trees:
        return nothing
    q_ref = traj_xy[0].copy()
    m_ref = np.median(map_xy[sel], axis=0)
    pb, s, a = _problem(
        traj_time,
        traj_xy - q_ref,
        traj_yaw,
        tree_xy[sel] - q_ref,
        map_xy[sel] - m_ref,
        along[sel],
        side[sel],
        prob[sel],
        tree_time[sel],
        ready[sel],
        cfg,
    )
    order = np.arange(sel.size)
    fr = _adaptive_filter(pb, cfg) if online else _filter(pb, cfg, online)
    if not fr.valid.any():
        return nothing
    if online:
        x, cov, valid, used = fr.x, fr.P, fr.valid, fr.used
    else:
        smoothed = _smooth(pb, fr, order, cfg)
        if smoothed is None:
            return nothing
        x, cov, used = smoothed
        valid = np.ones(pb.n_kf, dtype=bool)
    xv = np.where(valid[:, None], x, x[int(np.argmax(valid))])
    theta = xv[:, 2].copy()
    transform_rel = DriftingSimilarity(
        pb.kf_time,
        pb.q,
        xv[:, :2],
        theta,
        xv[:, 3],
        Interpolation.HOLD if online else Interpolation.LINEAR,
    )
    poses = _sample_poses(
        pb,
        xv,
        np.where(valid[:, None, None], cov, np.nan),
        valid,
        traj_time,
        traj_xy - q_ref,
        traj_yaw,
        s,
        a,
        transform_rel,
        online,
        cfg,
    )
    poses = Poses(
        poses.time,
        poses.x + m_ref[0],
        poses.y + m_ref[1],
        poses.yaw,
        poses.std_m,
        poses.std_x,
        poses.std_y,
        poses.std_yaw,
        mode,
    )
    transform = DriftingSimilarity(
        pb.kf_time,
        pb.q + q_ref,
        xv[:, :2] + m_ref,
        theta,
        xv[:, 3],
        transform_rel.interpolation,
    )
    kf_std = np.where(valid, np.sqrt(np.abs(cov[:, 0, 0]) + np.abs(cov[:, 1, 1])), np.nan)
    used_all = np.zeros(n_trees, dtype=bool)
    used_all[sel[used]] = True
    return PoseEstimate(poses, transform, kf_std, used_all, fr.n_restarts if online else 0)


def _map_row_geometry(tree_map: TreeMap, tree: NDArray[np.int64]) -> tuple[NDArray, NDArray]:
    """Per map tree ``tree`` (J,): the map pass's direction of travel there (rad) and the side
    of that travel the tree is on (+1 left, -1 right, 0 unknown), from the row pass paths."""
    trees, rows = tree_map.trees, tree_map.rows
    travel = rows.heading + np.where(rows.gear < 0, np.pi, 0.0)
    by_row = dict(zip(rows.row_id.tolist(), travel.tolist(), strict=True))
    along = np.array([by_row.get(int(r), 0.0) for r in trees.row_id[tree]], dtype=np.float64)
    side = np.zeros(tree.size)
    for r, path in zip(rows.row_id.tolist(), rows.paths, strict=False):
        path = np.asarray(path, dtype=np.float64)
        mine = np.flatnonzero(trees.row_id[tree] == r)
        if mine.size == 0 or path.shape[0] < 2:
            continue
        xy = np.column_stack([trees.x[tree[mine]], trees.y[tree[mine]]])
        near = np.argmin(((xy[:, None, :] - path[None, :, :]) ** 2).sum(-1), axis=1)
        # the path runs in time order: its local direction is the direction of travel
        lo = np.clip(near - 4, 0, path.shape[0] - 1)
        hi = np.clip(near + 4, 0, path.shape[0] - 1)
        d = path[hi] - path[lo]
        good = np.hypot(d[:, 0], d[:, 1]) > 0
        along[mine[good]] = np.arctan2(d[good, 1], d[good, 0])
        off = xy - path[near]
        side[mine[good]] = np.sign(d[good, 0] * off[good, 1] - d[good, 1] * off[good, 0])
    return along, side


def _ready(query: SurveyTrees, ready_time: NDArray[np.float64] | None) -> NDArray[np.float64]:
    return tree_ready_times(query) if ready_time is None else np.asarray(ready_time, np.float64)


def platform_poses(
    tree_map: TreeMap,
    query: SurveyTrees,
    matches: Matches,
    cfg: PoseConfig | None = None,
    ready_time: NDArray[np.float64] | None = None,
) -> PoseEstimate:
    """The query trajectory's poses in the map's frame from its matches (:func:`estimate_poses`).

    Parameters
    ----------
    tree_map : TreeMap
    query : SurveyTrees
        The query survey's trees (:func:`treeloc.pipeline.map_survey`).
    matches : Matches
        :func:`treeloc.localise.localise_trees` of ``query`` against ``tree_map``; its mode
        (online / offline) is the poses' mode.
    cfg : PoseConfig, optional
        Default: the query's config (``query.config.pose``).
    ready_time : (K,) float64, optional
        Online: when each tree may be used; default :func:`tree_ready_times` of ``query``.
    """
    cfg = cfg or query.config.pose
    survey = query.survey
    traj = survey.trajectory
    origin = np.asarray(survey.origin, dtype=np.float64)[:2]
    t = query.trees
    if len(matches) != len(t):
        raise ValueError("matches must have one entry per query tree")
    mt = tree_map.trees
    tree = np.asarray(matches.tree, dtype=np.int64)
    return estimate_poses(
        traj.time,
        traj.xyz[:, :2] + origin,
        traj.yaw,
        np.column_stack([t.x, t.y]) + origin,
        np.column_stack([mt.x[tree], mt.y[tree]]),
        *_map_row_geometry(tree_map, tree),
        matches.probability,
        t.time,
        matches.mode,
        ready_time=_ready(query, ready_time) if matches.mode is Mode.ONLINE else None,
        cfg=cfg,
    )
