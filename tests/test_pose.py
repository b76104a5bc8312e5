"""Platform pose: the estimator against known truth (synthetic orchards, then a simulated survey
through the CLI), its online causality, kidnapped start, robustness and std_m calibration."""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from scipy import sparse

from treeloc.alignment import DriftingSimilarity, Interpolation, Similarity2D
from treeloc.config import Mode, PoseConfig
from treeloc.pose import POSES_COLUMNS, block_tridiagonal_marginals, estimate_poses

# --- synthetic orchard: two rows of trunks, a serpentine through them, a drifting query frame --


@dataclass
class Synthetic:
    time: np.ndarray
    query_xy: np.ndarray
    query_yaw: np.ndarray
    true_xy: np.ndarray
    true_yaw: np.ndarray
    in_row: np.ndarray
    tree_q: np.ndarray
    tree_map: np.ndarray
    along: np.ndarray
    side: np.ndarray
    tree_time: np.ndarray
    ready: np.ndarray


def synthetic(
    seed: int,
    row_m: float = 60.0,
    spacing_m: float = 5.0,
    lateral_m: float = 2.5,
    along_sigma: float = 0.2,
    lateral_sigma: float = 0.03,
) -> Synthetic:
    """Drive +x along y=0 (trees at y=-lateral, on the right), U-turn of radius 3 m, drive -x
    along y=6 (trees at y=6+lateral, on the right); 10 Hz. The query frame is the map frame
    under a slowly drifting similarity (rotation, scale, translation) with a random offset."""
    rng = np.random.default_rng(seed)
    speed, dt, radius = 1.2, 0.1, 3.0
    n_row = int(row_m / (speed * dt))
    x1 = np.linspace(0, row_m, n_row)
    ang = np.linspace(-np.pi / 2, np.pi / 2, int(np.pi * radius / (speed * dt)))
    turn = np.column_stack([row_m + radius * np.cos(ang), radius + radius * np.sin(ang)])
    row1 = np.column_stack([x1, np.zeros(n_row)])
    row2 = np.column_stack([x1[::-1], np.full(n_row, 2 * radius)])
    xy = np.vstack([row1, turn[1:-1], row2])
    yaw = np.concatenate([np.zeros(n_row), ang[1:-1] + np.pi / 2, np.full(n_row, np.pi)])
    t = 1000.0 + dt * np.arange(xy.shape[0])
    in_row = np.concatenate(
        [np.ones(n_row, bool), np.zeros(ang.size - 2, bool), np.ones(n_row, bool)]
    )
    # trunks beside both rows, seen when the vehicle passes them
    tx = np.arange(spacing_m / 2, row_m - 8.0, spacing_m)  # no trees in the last 8 m: a headland
    trees1 = np.column_stack([tx, np.full(tx.size, -lateral_m)])
    trees2 = np.column_stack([tx[::-1], np.full(tx.size, 2 * radius + lateral_m)])
    trees = np.vstack([trees1, trees2])
    t_seen = np.concatenate(
        [np.interp(tx, x1, t[:n_row]), np.interp(tx[::-1], x1[::-1], t[-n_row:][::-1])]
    )
    along = np.concatenate([np.zeros(tx.size), np.full(tx.size, np.pi)])
    side = -np.ones(trees.shape[0])  # on the right of the direction of travel
    # the drifting query frame: query = s(t) R(th(t)) (map - c) + d(t)
    th0, s0 = rng.uniform(-np.pi, np.pi), 1.0 + rng.normal(0, 0.003)
    omega = rng.choice([-1, 1]) * rng.uniform(2e-5, 6e-5)  # rad/s (a few tenths deg / 100 m)
    drift = rng.uniform(-3e-3, 3e-3, 2)  # m/s
    offset = rng.uniform(-500, 500, 2)

    def to_query(p: np.ndarray, tt: np.ndarray) -> np.ndarray:
        th = th0 + omega * (tt - t[0])
        c, s = np.cos(th), np.sin(th)
        return (
            s0 * np.column_stack([c * p[:, 0] - s * p[:, 1], s * p[:, 0] + c * p[:, 1]])
            + offset
            + drift * (tt - t[0])[:, None]
        )

    q_xy = to_query(xy, t)
    q_yaw = yaw + th0 + omega * (t - t[0])
    rot = np.where(along == 0, 0.0, np.pi)
    noise = np.column_stack(
        [rng.normal(0, along_sigma, trees.shape[0]), rng.normal(0, lateral_sigma, trees.shape[0])]
    )
    c, s = np.cos(rot), np.sin(rot)
    noise = np.column_stack([c * noise[:, 0] - s * noise[:, 1], s * noise[:, 0] + c * noise[:, 1]])
    tree_q = to_query(trees + noise / np.sqrt(2), t_seen)
    tree_map = trees - noise / np.sqrt(2)
    return Synthetic(
        t, q_xy, q_yaw, xy, yaw, in_row, tree_q, tree_map, along, side, t_seen, t_seen + 1.5
    )


def _run(
    sy: Synthetic,
    mode: Mode,
    prob: np.ndarray | None = None,
    cfg: PoseConfig | None = None,
    map_xy: np.ndarray | None = None,
):  # type: ignore[no-untyped-def]
    p = np.full(sy.tree_q.shape[0], 0.99) if prob is None else prob
    est = estimate_poses(
        sy.time,
        sy.query_xy,
        sy.query_yaw,
        sy.tree_q,
        sy.tree_map if map_xy is None else map_xy,
        sy.along,
        sy.side,
        p,
        sy.tree_time,
        mode,
        ready_time=sy.ready,
        cfg=cfg,
    )
    idx = np.searchsorted(sy.time, est.poses.time)
    err = np.hypot(est.poses.x - sy.true_xy[idx, 0], est.poses.y - sy.true_xy[idx, 1])
    return est, idx, err


@pytest.mark.parametrize("mode", [Mode.OFFLINE, Mode.ONLINE])
def test_synthetic_poses_match_the_truth(mode: Mode) -> None:
    sy = synthetic(seed=1)
    est, idx, err = _run(sy, mode)
    ps = est.poses
    assert len(ps) > 0.9 * sy.time.size
    assert np.all(np.isfinite(np.column_stack([ps.columns()[c] for c in POSES_COLUMNS])))
    assert np.all(np.diff(ps.time) > 0) and np.isin(ps.time, sy.time).all()
    row = sy.in_row[idx]
    assert np.median(err[row]) < (0.1 if mode is Mode.OFFLINE else 0.2)
    assert np.percentile(err[row], 95) < (0.3 if mode is Mode.OFFLINE else 0.5)
    yaw_err = np.abs(np.angle(np.exp(1j * (ps.yaw - sy.true_yaw[idx]))))
    assert np.median(yaw_err) < np.radians(1.0)
    np.testing.assert_allclose(ps.std_m, np.hypot(ps.std_x, ps.std_y))
    # the map-frame transform carries the query trunks onto the map trunks
    moved = est.transform.apply(sy.tree_q, sy.tree_time)
    assert np.median(np.linalg.norm(moved - sy.tree_map, axis=1)) < 0.3


def test_std_m_is_calibrated_on_synthetic_surveys() -> None:
    """Pooled over seeds, the fraction of poses within 1 std_m is near the 63-68% of a
    calibrated 2D Gaussian (a band: the errors of one survey are correlated along it)."""
    within = {Mode.OFFLINE: [], Mode.ONLINE: []}
    for seed in range(12):
        sy = synthetic(seed)
        for mode in within:
            est, _idx, err = _run(sy, mode)
            within[mode].append(err <= est.poses.std_m)
    for mode, w in within.items():
        frac = float(np.concatenate(w).mean())
        print(mode, frac)
        assert 0.5 <= frac <= 0.85, (mode, frac)


def test_online_std_m_stays_honest_with_trunk_outliers() -> None:
    """About a fifth of the trunk pairs 0.7-1.5 m off along the row (a trunk hidden by the lowest
    canopy, a merged pair), as simulated and real surveys have them: online, an outlier early in
    a row must neither bias the pose for the rest of it while std_m stays small, nor get the
    next good trees rejected. Pooled over seeds, the errors within 1 std_m stay in the band."""
    within, med = [], []
    for seed in range(12):
        sy = synthetic(seed)
        rng = np.random.default_rng(100 + seed)
        n = sy.tree_q.shape[0]
        bad = rng.random(n) < 0.15
        bad[[2, 4, n // 2 + 2, n // 2 + 4]] = True  # early in each row, where it hurts most
        off = rng.uniform(0.7, 1.5, bad.sum()) * rng.choice([-1.0, 1.0], bad.sum())
        map_xy = sy.tree_map.copy()
        map_xy[bad] += off[:, None] * np.column_stack(
            [np.cos(sy.along[bad]), np.sin(sy.along[bad])]
        )
        est, idx, err = _run(sy, Mode.ONLINE, map_xy=map_xy)
        within.append(err <= est.poses.std_m)
        med.append(np.median(err[sy.in_row[idx]]))
    frac = float(np.concatenate(within).mean())
    print("online within 1 std_m", frac, "median error", np.median(med))
    # (a Huber update with a hard gate: 54%, the outliers pulling the pose while std_m shrank)
    assert 0.6 <= frac <= 0.85
    assert np.median(med) < 0.25


def test_bank_of_identical_filters_is_the_single_filter() -> None:
    """Mixing filters that are all the same model gives that model back: the weights sum to one
    and the spread between equal means adds nothing."""
    sy = synthetic(seed=4)
    one, _i, _e = _run(sy, Mode.ONLINE, cfg=PoseConfig(process_noise_scales=(1.0,)))
    two, _i, _e = _run(sy, Mode.ONLINE, cfg=PoseConfig(process_noise_scales=(1.0, 1.0, 1.0)))
    for c in POSES_COLUMNS:
        np.testing.assert_allclose(two.poses.columns()[c], one.poses.columns()[c], atol=1e-12)


def test_bank_of_random_walks_follows_the_survey_not_the_setting() -> None:
    """Precise trunks and an odometry that does not wander: one filter with the configured random
    walk is far too cautious (nearly every error within 1 std_m), the bank moves its weight to
    the smaller walks the innovations support and is nearer the calibrated 63-68%, with errors
    as small. On the default synthetic surveys (coarse trunks, a frame that drifts through the
    U-turn) it stays in the band."""
    single = PoseConfig(process_noise_scales=(1.0,))
    bank = PoseConfig()
    within: dict[str, list[np.ndarray]] = {"single": [], "bank": []}
    errors: dict[str, list[np.ndarray]] = {"single": [], "bank": []}
    for seed in range(8):
        sy = synthetic(seed, along_sigma=0.04, lateral_sigma=0.01, spacing_m=3.0)
        for name, cfg in (("single", single), ("bank", bank)):
            est, _idx, err = _run(sy, Mode.ONLINE, cfg=cfg)
            within[name].append(err <= est.poses.std_m)
            errors[name].append(err)
    frac = {k: float(np.concatenate(v).mean()) for k, v in within.items()}
    med = {k: float(np.median(np.concatenate(v))) for k, v in errors.items()}
    print(frac, med)
    assert frac["single"] > 0.95
    assert frac["bank"] < frac["single"] - 0.1
    assert med["bank"] < 1.1 * med["single"]
    coarse = []
    for seed in range(12):
        est, _idx, err = _run(synthetic(seed), Mode.ONLINE, cfg=bank)
        coarse.append(err <= est.poses.std_m)
    assert 0.58 <= float(np.concatenate(coarse).mean()) <= 0.76


def test_mixture_update_is_continuous_and_widens_when_in_doubt() -> None:
    """The online update weighs a match by its inlier responsibility: the state moves
    continuously (no jump where a hard threshold would be) and hardly at all for a gross outlier,
    and an innovation of doubtful nature leaves the pose less certain than a clean one."""
    from treeloc.pose import _match_evidence, _mixture_update

    cfg = PoseConfig()
    x = np.array([0.0, 0.0, 0.1, 0.0])
    P = np.diag([0.04, 0.04, 1e-4, 1e-4])
    h = np.hstack([np.eye(2), np.zeros((2, 2))])
    r = np.diag([0.2**2, 0.05**2])
    s_sd = np.sqrt(P[0, 0] + r[0, 0])
    ds = np.linspace(0.0, 6.0, 601)
    moved, var = [], []
    for d in ds:
        nu = np.array([d * s_sd, 0.0])
        beta = _match_evidence(nu, h @ P @ h.T, r, 0.99, cfg)[0]
        xn, pn = _mixture_update(x, P, h, nu, r, beta)
        moved.append(xn[0] - x[0])
        var.append(pn[0, 0])
    moved_a = np.array(moved)
    assert np.abs(np.diff(moved_a)).max() < 0.01  # 1 cm per 0.01 sigma: no knife edge
    assert moved_a[ds <= 1.0][-1] > 0.9 * ds[ds <= 1.0][-1] * s_sd * P[0, 0] / s_sd**2
    assert moved_a[-1] < 0.01 * ds[-1] * s_sd  # a gross outlier barely moves it
    var_a = np.array(var)
    clean = var_a[0]
    assert var_a.max() > 1.5 * clean  # in doubt (about 3-4 sigma): wider than a clean update
    assert var_a[-1] == pytest.approx(P[0, 0], rel=0.05)  # an outlier: nearly the prior
    # a less probable match is believed less
    nu = np.array([2.0 * s_sd, 0.0])
    assert (
        _match_evidence(nu, h @ P @ h.T, r, 0.6, cfg)[0]
        < _match_evidence(nu, h @ P @ h.T, r, 0.99, cfg)[0]
    )


def test_online_poses_use_only_the_past() -> None:
    """Cutting the survey at time T (trajectory and matches usable after T) leaves every online
    pose before T unchanged; offline poses before T do change (they are smoothed)."""
    sy = synthetic(seed=3)
    full, _i, _e = _run(sy, Mode.ONLINE)
    cut = sy.time[0] + 0.3 * (sy.time[-1] - sy.time[0])  # within the first row
    keep_t = sy.time <= cut
    keep_j = sy.ready <= cut
    part = Synthetic(
        sy.time[keep_t],
        sy.query_xy[keep_t],
        sy.query_yaw[keep_t],
        sy.true_xy[keep_t],
        sy.true_yaw[keep_t],
        sy.in_row[keep_t],
        sy.tree_q[keep_j],
        sy.tree_map[keep_j],
        sy.along[keep_j],
        sy.side[keep_j],
        sy.tree_time[keep_j],
        sy.ready[keep_j],
    )
    early, _i, _e = _run(part, Mode.ONLINE)
    before = full.poses.time <= cut - 2.0  # the cut itself is a keyframe of the shorter survey
    n = int(before.sum())
    assert n > 100
    for c in POSES_COLUMNS:
        np.testing.assert_allclose(
            early.poses.columns()[c][:n], full.poses.columns()[c][:n], rtol=0, atol=1e-8, err_msg=c
        )
    off_full, _i, _e = _run(sy, Mode.OFFLINE)
    off_part, _i, _e = _run(part, Mode.OFFLINE)
    last = (off_part.poses.time > cut - 5.0) & (off_part.poses.time <= cut - 1.0)
    k = np.searchsorted(off_full.poses.time, off_part.poses.time[last])
    moved = np.hypot(
        off_part.poses.x[last] - off_full.poses.x[k], off_part.poses.y[last] - off_full.poses.y[k]
    )
    assert moved.max() > 1e-3


def test_kidnapped_start_no_pose_until_confident() -> None:
    sy = synthetic(seed=4)
    prob = np.full(sy.tree_q.shape[0], 0.99)
    sure = PoseConfig().confident_probability
    prob[:4] = [0.2, 0.4, 0.5 * sure, 0.95 * sure]  # the localiser is not yet sure
    est, _idx, err = _run(sy, Mode.ONLINE, prob=prob)
    assert est.poses.time[0] >= sy.ready[4]
    assert est.poses.time[0] <= sy.ready[4] + 1.0
    assert np.median(err) < 0.25
    # no confident match at all: no pose at all (and no NaN rows)
    none, _i, _e = _run(sy, Mode.ONLINE, prob=np.full(prob.size, 0.95 * sure))
    assert len(none.poses) == 0 and none.transform is None


def test_turn_widens_std_and_trees_pull_it_back() -> None:
    sy = synthetic(seed=5)
    for mode in (Mode.ONLINE, Mode.OFFLINE):
        est, idx, _err = _run(sy, mode)
        std = est.poses.std_m
        in_row = sy.in_row[idx]
        turn_std = std[~in_row].max()
        t1 = sy.tree_time[sy.along == 0][-1]  # last tree of the first row
        assert turn_std > 1.05 * std[np.searchsorted(est.poses.time, t1 + 2.0)], mode
        # a few trees into the second row the std is back to its in-row level
        t2 = sy.tree_time[sy.along == np.pi][3]
        later = (est.poses.time > t2 + 2.0) & (est.poses.time < t2 + 10.0)
        assert np.median(std[later]) < (0.8 if mode is Mode.ONLINE else 0.95) * turn_std, mode


@pytest.mark.parametrize("mode", [Mode.OFFLINE, Mode.ONLINE])
def test_robust_to_wrong_matches(mode: Mode) -> None:
    """A tenth of the matches confidently wrong (the neighbouring tree, 5 m off)."""
    sy = synthetic(seed=6)
    rng = np.random.default_rng(6)
    wrong = rng.choice(
        np.arange(3, sy.tree_q.shape[0]), size=sy.tree_q.shape[0] // 10, replace=False
    )
    map_xy = sy.tree_map.copy()
    map_xy[wrong, 0] += 5.0 * np.where(rng.random(wrong.size) < 0.5, -1, 1)
    est, idx, err = _run(sy, mode, map_xy=map_xy)
    row = sy.in_row[idx]
    assert np.median(err[row]) < (0.12 if mode is Mode.OFFLINE else 0.25)
    assert not est.used[wrong].any()


# --- building blocks -----------------------------------------------------------------------------


def test_block_tridiagonal_marginals_match_the_dense_inverse() -> None:
    rng = np.random.default_rng(0)
    k, b = 7, 4
    j = sparse.random(60, k * b, density=0.0, random_state=0).tolil()
    rows = 0
    for i in range(k - 1):  # chain factors touching blocks i and i+1
        for _ in range(b):
            j[rows, i * b : (i + 2) * b] = rng.normal(size=2 * b)
            rows += 1
    for i in range(k):
        j[rows : rows + 2, i * b : (i + 1) * b] = rng.normal(size=(2, b))
        rows += 2
    jj = j[:rows].tocsr()
    info = (jj.T @ jj).tocsr() + sparse.identity(k * b) * 1e-3
    got = block_tridiagonal_marginals(info, b)
    dense = np.linalg.inv(info.toarray())
    for i in range(k):
        np.testing.assert_allclose(
            got[i], dense[i * b : (i + 1) * b, i * b : (i + 1) * b], rtol=1e-8, atol=1e-10
        )


def test_drifting_similarity_interpolates_its_keyframes() -> None:
    t = np.array([0.0, 10.0, 20.0])
    anchor = np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 1.0]])
    pos = np.array([[100.0, 50.0], [100.0, 60.0], [99.0, 70.0]])
    theta = np.array([np.pi / 2, np.pi / 2 + 0.01, np.pi / 2 + 0.02])
    ls = np.array([0.0, 0.001, 0.002])
    lin = DriftingSimilarity(t, anchor, pos, theta, ls, Interpolation.LINEAR)
    hold = DriftingSimilarity(t, anchor, pos, theta, ls, Interpolation.HOLD)
    # at a keyframe both are that keyframe's similarity, which maps its anchor to its position
    for k in range(3):
        sim = lin.at(k)
        assert isinstance(sim, Similarity2D)
        np.testing.assert_allclose(sim.apply(anchor[k]), pos[k][None], atol=1e-9)
        np.testing.assert_allclose(lin.apply(anchor[k], t[k]), pos[k][None], atol=1e-9)
        np.testing.assert_allclose(hold.apply(anchor[k], t[k]), pos[k][None], atol=1e-9)
    p = np.array([[5.0, 2.0]])
    mid = lin.apply(p, 5.0)
    np.testing.assert_allclose(mid, 0.5 * (lin.at(0).apply(p) + lin.at(1).apply(p)))
    np.testing.assert_allclose(hold.apply(p, 9.99), hold.at(0).apply(p))
    assert lin.apply_yaw(np.array([0.0]), 15.0)[0] == pytest.approx(np.pi / 2 + 0.015)
    with pytest.raises(ValueError):
        DriftingSimilarity(t[::-1], anchor, pos, theta, ls)


# --- the CLI on a simulated survey --------------------------------------------------------------


def _read_csv(path: Path) -> dict[str, np.ndarray]:
    with path.open() as fh:
        rows = list(csv.DictReader(fh))
    return {k: np.array([float(r[k]) for r in rows]) for k in rows[0]}


@pytest.mark.parametrize(
    ("mode", "transitions"), [("offline", None), ("online", None), ("online", "paper")]
)
def test_localise_writes_poses_against_truth(
    orchard: dict[str, Path], tmp_path: Path, mode: str, transitions: str | None
) -> None:
    from typer.testing import CliRunner

    from treeloc.cli import app
    from treeloc.simulate.frames import FrameTransform

    survey = orchard["repeat"]
    out, poses = tmp_path / "m.csv", tmp_path / "p.csv"
    # the default (turn-aware) transitions, and the paper's: online, the pose must stay honest
    # whichever way the localiser's posteriors come out
    extra = [] if transitions is None else ["--transitions", transitions]
    res = CliRunner().invoke(
        app,
        [
            "localise",
            str(survey),
            "-m",
            str(orchard["gpkg"]),
            "-o",
            str(out),
            "--mode",
            mode,
            "--poses",
            str(poses),
            "--quiet",
            *extra,
        ],
    )
    assert res.exit_code == 0, res.output
    for f in (
        out,
        poses,
        out.with_name(out.name + ".run.json"),
        poses.with_name(poses.name + ".run.json"),
    ):
        assert f.exists(), f
    assert json.loads(poses.with_name(poses.name + ".run.json").read_text())["command"].startswith(
        "localise"
    )
    with poses.open() as fh:
        header = next(csv.reader(fh))
    assert tuple(header[: len(POSES_COLUMNS)]) == POSES_COLUMNS
    p = _read_csv(poses)
    traj = _read_csv(survey / "trajectory.csv")
    assert all(np.isfinite(v).all() for v in p.values())
    assert np.isin(p["time"], traj["time"]).all() and np.all(np.diff(p["time"]) > 0)
    frame = FrameTransform.from_json((survey / "truth" / "frame.json").read_text())
    i = np.searchsorted(traj["time"], p["time"])
    true_xy = frame.to_orchard(np.column_stack([traj["x"], traj["y"]])[i], p["time"])
    err = np.hypot(p["x"] - true_xy[:, 0], p["y"] - true_xy[:, 1])
    passes = _read_csv_text(survey / "truth" / "passes.csv")
    in_row = np.zeros(traj["time"].size, bool)
    for a, b in zip(passes["t_start"], passes["t_end"], strict=True):
        in_row |= (traj["time"] >= a) & (traj["time"] <= b)
    row = in_row[i]
    print(
        mode,
        "median",
        np.median(err[row]),
        "p95",
        np.percentile(err[row], 95),
        "within",
        np.mean(err <= p["std_m"]),
        "coverage",
        row.sum() / in_row.sum(),
    )
    if mode == "offline":
        assert row.sum() > 0.95 * in_row.sum()
        assert np.median(err[row]) < 0.2 and np.percentile(err[row], 95) < 0.6
        # honest std_m: most errors within it, nearly all within 3 of it, and it is not vacuous
        # (one small survey's errors are too correlated for a sharp 1-sigma fraction: see
        # test_std_m_is_calibrated_on_synthetic_surveys and `treeloc experiment poses`)
        assert np.mean(err <= p["std_m"]) >= 0.5
        assert np.mean(err <= 3 * p["std_m"]) >= 0.97
        assert np.median(p["std_m"]) < 0.4
    else:  # a small survey: the localiser becomes confident a few trees in
        assert row.sum() > 0.5 * in_row.sum()
        assert np.median(err[row]) < 0.35 and np.percentile(err[row], 95) < 1.0
        # honest std_m online too: most errors within 1 std_m, nearly all within 3, and it is not
        # vacuous. (Before the mixture update an along-row trunk outlier early in the first pass
        # biased the filter while std_m stayed small: 37% within 1 std_m here.)
        assert np.mean(err <= p["std_m"]) >= 0.6
        assert np.mean(err <= 3 * p["std_m"]) >= 0.97
        assert np.median(p["std_m"]) < 0.4


def _read_csv_text(path: Path) -> dict[str, np.ndarray]:
    with path.open() as fh:
        rows = list(csv.DictReader(fh))
    out = {}
    for k in rows[0]:
        try:
            out[k] = np.array([float(r[k]) for r in rows])
        except ValueError:
            out[k] = np.array([r[k] for r in rows])
    return out


def test_poses_all_or_nothing(orchard: dict[str, Path], tmp_path: Path) -> None:
    """An existing POSES.csv (no --overwrite) fails before anything is written."""
    from typer.testing import CliRunner

    from treeloc.cli import app

    out, poses = tmp_path / "m.csv", tmp_path / "p.csv"
    poses.write_text("keep\n")
    res = CliRunner().invoke(
        app,
        [
            "localise",
            str(orchard["repeat"]),
            "-m",
            str(orchard["gpkg"]),
            "-o",
            str(out),
            "--poses",
            str(poses),
            "--quiet",
        ],
    )
    assert res.exit_code == 2
    assert not out.exists() and poses.read_text() == "keep\n"
    res = CliRunner().invoke(
        app,
        [
            "localise",
            str(orchard["repeat"]),
            "-m",
            str(orchard["gpkg"]),
            "-o",
            str(out),
            "--poses",
            str(out),
            "--quiet",
        ],
    )
    assert res.exit_code == 2 and not out.exists()


# --- the experiment's pooling, table and plot ---------------------------------------------------


def test_experiment_pools_runs_and_plots(tmp_path: Path) -> None:
    from treeloc.experiments.poses import PoseRun, PosesResult, _stats, format_poses, write_poses

    def run(
        mode: Mode, err: np.ndarray, std: np.ndarray, in_row: np.ndarray, n_in_row: int
    ) -> PoseRun:
        t = np.arange(err.size, dtype=np.float64)
        xy = np.column_stack([t, np.zeros_like(t)])
        return PoseRun(
            "repeat",
            0,
            1,
            mode,
            t,
            xy + err[:, None] * [0.0, 1.0],
            xy,
            err,
            np.zeros_like(t),
            std,
            in_row,
            in_row.sum() / n_in_row,
            n_in_row,
            0,
            xy,
        )

    a = run(
        Mode.OFFLINE,
        np.array([0.1, 0.2, 0.3, 0.4]),
        np.full(4, 0.25),
        np.array([1, 1, 1, 0], bool),
        4,
    )
    b = run(Mode.OFFLINE, np.array([0.5, 0.6]), np.full(2, 0.55), np.array([1, 1], bool), 6)
    st = _stats("repeat", Mode.OFFLINE, [a, b])
    assert st.median_m == pytest.approx(np.median([0.1, 0.2, 0.3, 0.5, 0.6]))
    assert st.within_1sigma == pytest.approx(3 / 6)  # 0.1, 0.2 and 0.5 within their std
    assert st.coverage == pytest.approx((3 + 2) / (4 + 6))  # pooled over in-row samples
    res = PosesResult([a, b], [st, _stats("all", Mode.OFFLINE, [a, b])], 1, True)
    text = format_poses(res)
    assert "repeat" in text and "offline: median NOT met" in text  # 0.3 m > 0.15 m
    write_poses(res, tmp_path, np.array([[0.0, 1.0], [2.0, 1.0]]))
    png = (tmp_path / "poses.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    assert (tmp_path / "poses.csv").read_text().splitlines()[1].startswith("repeat,offline,2,")


def test_causal_heading_mean_and_spread_of_a_weaving_vehicle() -> None:
    """The heading a one-match start uses is the circular mean of the yaw over the last metres,
    and its spread there (a weave of amplitude A: about A / sqrt(2)) widens that start's
    heading uncertainty; a vehicle that drives straight has none."""
    from treeloc.pose import _causal_heading

    s = np.linspace(0.0, 60.0, 6001)
    at = np.array([3000, 6000])
    straight = np.full(s.size, 3.1)
    mean, spread = _causal_heading(s, straight, at, 15.0)
    np.testing.assert_allclose(mean, 3.1, atol=1e-12)
    np.testing.assert_allclose(spread, 0.0, atol=1e-5)
    amp = np.radians(4.0)
    weave = 3.1 + amp * np.sin(2 * np.pi * s / 7.5)  # two whole periods in the window
    mean, spread = _causal_heading(s, weave, at, 15.0)
    np.testing.assert_allclose(np.angle(np.exp(1j * (mean - 3.1))), 0.0, atol=2e-3)
    np.testing.assert_allclose(spread, amp / np.sqrt(2), rtol=0.02)
    # across the +-pi cut the mean is the circular one
    mean, _spread = _causal_heading(s, np.pi + amp * np.sin(2 * np.pi * s / 7.5), at, 15.0)
    np.testing.assert_allclose(np.abs(np.angle(np.exp(1j * (mean - np.pi)))), 0.0, atol=2e-3)
