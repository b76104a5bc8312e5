"""Platform pose on simulated surveys against the truth: ``treeloc experiment poses``.

Per orchard seed ``k`` (``seeds`` orchards): the map (``Scenario.MAP``, seed 0) and the query
surveys repeat (seeds 1, 2, 3: the two sides of a line, another day, a drifting odometry
frame), reverse (seed 1: a row driven in reverse gear) and kidnap (seed 1: starting halfway
along a row). Each query is localised by the real pipeline (:func:`treeloc.localise.localise_trees`,
kidnapped: no start row) online and offline, and its poses (:func:`treeloc.pose.platform_poses`)
are compared with the truth:

* true pose: the query trajectory carried into the orchard frame (the map's frame, in which the
  map survey is written) by the simulator's survey-to-orchard transform (``truth/frame.json``):
  ``xy_true = frame.to_orchard(xy, t)``, ``yaw_true = yaw - theta(t)``;
* errors "along the rows": at trajectory times inside a true row pass (``truth/passes.csv``);
* coverage: the fraction of in-row trajectory samples that have a pose;
* calibration: the fraction of poses whose 2D error is at most their ``std_m``.

Mapped surveys are cached in-process and on disk under ``out/poses_cache`` (without their
points: the trajectory, trees, row passes and tree ready times are all the poses need).
"""

from __future__ import annotations

import dataclasses
import hashlib
import pickle
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, TypeVar, cast

import numpy as np
from numpy.typing import NDArray

from treeloc.config import Mode, TreelocConfig
from treeloc.io.atomic import atomic_path, write_bytes, write_text

if TYPE_CHECKING:
    from treeloc.pipeline import SurveyTrees
    from treeloc.simulate.frames import FrameTransform
    from treeloc.treemap import TreeMap

__all__ = [
    "POSE_SCENARIOS",
    "PoseCase",
    "PoseRun",
    "PoseStats",
    "PosesResult",
    "evaluate_poses",
    "format_poses",
    "plot_poses",
    "pose_truth",
    "run_poses",
]

Say = Callable[[str], None]

#: (scenario, survey seeds) of the query surveys
POSE_SCENARIOS: tuple[tuple[str, tuple[int, ...]], ...] = (
    ("repeat", (1, 2, 3)),
    ("reverse", (1,)),
    ("kidnap", (1,)),
)

_CACHE: dict[tuple[object, ...], object] = {}
_T = TypeVar("_T")


@dataclass(frozen=True)
class PoseCase:
    """One mapped simulated survey with the truth the pose evaluation needs.

    Attributes
    ----------
    scenario : str
    orchard_seed, seed : int
    query : SurveyTrees
        The pipeline's result, without the survey's points (trajectory, trees and passes kept).
    ready_time : (K,) float64
        Time of each tree's last point (:func:`treeloc.pose.tree_ready_times`).
    frame : FrameTransform
        Survey frame <-> orchard (map) frame (``truth/frame.json``).
    pass_windows : (P, 2) float64
        ``t_start, t_end`` of the true row passes (``truth/passes.csv``).
    orchard_xy : (T, 2) float64
        True trunks in the orchard frame (for plots).
    """

    scenario: str
    orchard_seed: int
    seed: int
    query: SurveyTrees
    ready_time: NDArray[np.float64]
    frame: FrameTransform
    pass_windows: NDArray[np.float64]
    orchard_xy: NDArray[np.float64]


@dataclass(frozen=True)
class PoseRun:
    """Poses of one survey in one mode, against the truth.

    Attributes
    ----------
    scenario, orchard_seed, seed, mode : which survey and mode.
    time : (P,) float64
        Times with a pose.
    xy, true_xy : (P, 2) float64
        Estimated and true positions (map frame, m).
    error_m : (P,) float64
        2D position error (m).
    yaw_error_rad : (P,) float64
        Absolute yaw error (rad).
    std_m : (P,) float64
        The poses' ``std_m``.
    in_row : (P,) bool
        Pose inside a true row pass.
    coverage : float
        Fraction of in-row trajectory samples that have a pose.
    n_in_row : int
        In-row trajectory samples.
    n_restarts : int
        Online filter restarts.
    path_xy : (M, 2) float64
        The whole true path (for plots).
    """

    scenario: str
    orchard_seed: int
    seed: int
    mode: Mode
    time: NDArray[np.float64]
    xy: NDArray[np.float64]
    true_xy: NDArray[np.float64]
    error_m: NDArray[np.float64]
    yaw_error_rad: NDArray[np.float64]
    std_m: NDArray[np.float64]
    in_row: NDArray[np.bool_]
    coverage: float
    n_in_row: int
    n_restarts: int
    path_xy: NDArray[np.float64]


@dataclass(frozen=True)
class PoseStats:
    """Pooled figures of merit of several runs (errors along the rows)."""

    scenario: str
    mode: Mode
    n_surveys: int
    median_m: float
    p95_m: float
    yaw_median_deg: float
    yaw_p95_deg: float
    within_1sigma: float
    within_1sigma_in_row: float
    coverage: float


@dataclass(frozen=True)
class PosesResult:
    """What ``treeloc experiment poses`` measured."""

    runs: list[PoseRun]
    stats: list[PoseStats]
    seeds: int
    small: bool
    tree_xy: NDArray[np.float64] = dataclasses.field(default_factory=lambda: np.zeros((0, 2)))
    """Map trunks of the first orchard (for the plot)."""

    def format(self) -> str:
        """The table (:func:`format_poses`)."""
        return format_poses(self)

    def write(self, out: Path) -> None:
        """``poses.txt``, ``poses.csv`` and ``poses.png`` under ``out``."""
        write_poses(self, out, self.tree_xy)


def pose_truth(
    frame: FrameTransform,
    time: NDArray[np.float64],
    xy: NDArray[np.float64],
    yaw: NDArray[np.float64],
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """True map-frame positions (M, 2) and headings (M,) of query-frame poses at times (M,).

    ``xy`` are absolute query-frame coordinates (with the survey origin added back).
    """
    true_xy = frame.to_orchard(np.asarray(xy, dtype=np.float64), time)
    true_yaw = np.asarray(yaw, dtype=np.float64) - frame.theta(time)
    return true_xy, true_yaw


def _slim(query: SurveyTrees) -> SurveyTrees:
    survey = dataclasses.replace(query.survey, xyz=np.zeros((0, 3)), gps_time=np.zeros(0))
    e = np.zeros(0, dtype=np.int64)
    z = np.zeros(0)
    passes = [
        dataclasses.replace(
            p, point_index=e, point_s=z, point_lateral=z, point_height=z, point_slice=e
        )
        for p in query.passes
    ]
    return dataclasses.replace(query, survey=survey, passes=passes)


def _cached(key: tuple[object, ...], cache_dir: Path | None, make: Callable[[], _T]) -> _T:
    if key in _CACHE:
        return cast(_T, _CACHE[key])
    path = None
    if cache_dir is not None:
        path = cache_dir / ("_".join(str(k) for k in key) + ".pkl")
        if path.exists():
            _CACHE[key] = pickle.loads(path.read_bytes())
            return cast(_T, _CACHE[key])
    value = make()
    _CACHE[key] = value
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        write_bytes(path, pickle.dumps(value))
    return value


def _cfg_key(cfg: TreelocConfig) -> str:
    d = cfg.model_dump(mode="json")
    # the pose and localiser settings do not change the mapped surveys (evaluate_poses passes
    # its own)
    d.pop("pose", None)
    d.pop("localisation", None)
    return hashlib.sha1(repr(sorted(d.items())).encode()).hexdigest()[:10]


def load_map(
    orchard_seed: int,
    small: bool,
    cfg: TreelocConfig,
    cache_dir: Path | None = None,
    say: Say | None = None,
) -> TreeMap:
    """The map of orchard ``orchard_seed`` (simulated map survey, seed 0), cached."""

    def make() -> TreeMap:
        from treeloc.pipeline import map_survey
        from treeloc.simulate import Scenario, simulate
        from treeloc.treemap import TreeMap

        sim = simulate(Scenario.MAP, orchard_seed=orchard_seed, seed=0, small=small)
        tm = TreeMap.from_survey_trees(map_survey(sim.survey, cfg))
        if say is not None:
            say(f"  map orchard {orchard_seed}: {tm.n_trees} trees in {len(tm.rows)} row passes")
        return tm

    key = ("map", orchard_seed, 0, "small" if small else "full", _cfg_key(cfg))
    return _cached(key, cache_dir, make)


def load_case(
    scenario: str,
    orchard_seed: int,
    seed: int,
    small: bool,
    cfg: TreelocConfig,
    cache_dir: Path | None = None,
    say: Say | None = None,
) -> PoseCase:
    """Simulate and map one query survey (cached)."""

    def make() -> PoseCase:
        from treeloc.pipeline import map_survey
        from treeloc.pose import tree_ready_times
        from treeloc.simulate import Scenario, simulate

        sim = simulate(Scenario(scenario), orchard_seed=orchard_seed, seed=seed, small=small)
        query = map_survey(sim.survey, cfg)
        p = sim.truth.passes
        tr = sim.truth.trees
        case = PoseCase(
            scenario,
            orchard_seed,
            seed,
            _slim(query),
            tree_ready_times(query),
            sim.truth.frame,
            np.column_stack([p["t_start"], p["t_end"]]).astype(np.float64),
            np.column_stack([tr["orchard_x"], tr["orchard_y"]]).astype(np.float64),
        )
        if say is not None:
            say(
                f"  {scenario} orchard {orchard_seed} seed {seed}: {len(query.trees)} trees, "
                f"{len(query.passes)} row passes"
            )
        return case

    key = (scenario, orchard_seed, seed, "small" if small else "full", _cfg_key(cfg))
    return _cached(key, cache_dir, make)


def evaluate_poses(tree_map: TreeMap, case: PoseCase, mode: Mode, cfg: TreelocConfig) -> PoseRun:
    """Localise one case in one mode, estimate its poses and compare them with the truth."""
    from treeloc.localise import localise_trees
    from treeloc.pose import platform_poses

    q = case.query
    matches = localise_trees(tree_map, q, Mode(mode), cfg=cfg.localisation)
    est = platform_poses(
        tree_map,
        q,
        matches,
        cfg.pose,
        ready_time=case.ready_time if Mode(mode) is Mode.ONLINE else None,
    )
    traj = q.survey.trajectory
    origin = np.asarray(q.survey.origin, dtype=np.float64)[:2]
    path_xy, path_yaw = pose_truth(case.frame, traj.time, traj.xyz[:, :2] + origin, traj.yaw)
    in_row_all = np.zeros(traj.time.size, dtype=bool)
    for a, b in case.pass_windows:
        in_row_all |= (traj.time >= a) & (traj.time <= b)
    ps = est.poses
    idx = np.searchsorted(traj.time, ps.time)
    xy = np.column_stack([ps.x, ps.y])
    err = np.linalg.norm(xy - path_xy[idx], axis=1)
    yaw_err = np.abs(np.angle(np.exp(1j * (ps.yaw - path_yaw[idx]))))
    in_row = in_row_all[idx]
    coverage = float(in_row.sum() / max(int(in_row_all.sum()), 1))
    return PoseRun(
        case.scenario,
        case.orchard_seed,
        case.seed,
        Mode(mode),
        ps.time,
        xy,
        path_xy[idx],
        err,
        yaw_err,
        ps.std_m,
        in_row,
        coverage,
        int(in_row_all.sum()),
        est.n_restarts,
        path_xy,
    )


def _stats(name: str, mode: Mode, runs: Sequence[PoseRun]) -> PoseStats:
    def cat(f: Callable[[PoseRun], NDArray]) -> NDArray:
        return np.concatenate([f(r) for r in runs]) if runs else np.zeros(0)

    e = cat(lambda r: r.error_m[r.in_row])
    y = np.degrees(cat(lambda r: r.yaw_error_rad[r.in_row]))
    within = cat(lambda r: r.error_m <= r.std_m)
    within_row = cat(lambda r: (r.error_m <= r.std_m)[r.in_row])
    n_in = np.array([r.n_in_row for r in runs], dtype=np.float64)
    covered = np.array([r.coverage * r.n_in_row for r in runs], dtype=np.float64)

    def q(v: NDArray, p: float) -> float:
        return float(np.percentile(v, p)) if v.size else float("nan")

    return PoseStats(
        name,
        mode,
        len(runs),
        q(e, 50),
        q(e, 95),
        q(y, 50),
        q(y, 95),
        float(within.mean()) if within.size else float("nan"),
        float(within_row.mean()) if within_row.size else float("nan"),
        float(covered.sum() / n_in.sum()) if n_in.sum() > 0 else float("nan"),
    )


def run_poses(
    seeds: int = 2,
    small: bool = False,
    cache_dir: Path | None = None,
    say: Say | None = None,
    cfg: TreelocConfig | None = None,
) -> PosesResult:
    """Poses of the repeat, reverse and kidnap surveys of ``seeds`` orchards, online and offline.

    Returns
    -------
    PosesResult
        Every run, and pooled statistics per scenario and mode and over all scenarios.
    """
    cfg = cfg or TreelocConfig()
    runs: list[PoseRun] = []
    tree_xy = np.zeros((0, 2))
    for k in range(int(seeds)):
        tree_map = load_map(k, small, cfg, cache_dir, say)
        if k == 0:
            tree_xy = np.column_stack([tree_map.trees.x, tree_map.trees.y])
        for scenario, survey_seeds in POSE_SCENARIOS:
            for s in survey_seeds:
                case = load_case(scenario, k, s, small, cfg, cache_dir, say)
                for mode in (Mode.OFFLINE, Mode.ONLINE):
                    runs.append(evaluate_poses(tree_map, case, mode, cfg))
    stats = []
    for mode in (Mode.OFFLINE, Mode.ONLINE):
        for scenario, _ in POSE_SCENARIOS:
            sel = [r for r in runs if r.scenario == scenario and r.mode is mode]
            stats.append(_stats(scenario, mode, sel))
        stats.append(_stats("all", mode, [r for r in runs if r.mode is mode]))
    return PosesResult(runs, stats, int(seeds), bool(small), tree_xy)


#: targets of the platform-pose issue: (median m, p95 m) per mode; coverage; 1-sigma band
TARGETS = {Mode.OFFLINE: (0.15, 0.5), Mode.ONLINE: (0.3, 1.0)}
TARGET_COVERAGE = 0.95
TARGET_WITHIN = (0.60, 0.76)


def format_poses(res: PosesResult) -> str:
    """The result as a table with the targets."""
    head = (
        f"{'scenario':9s} {'mode':8s} {'n':>3s} {'median m':>9s} {'p95 m':>7s} "
        f"{'yaw med deg':>11s} {'yaw p95 deg':>11s} {'<=1sigma':>8s} {'(in row)':>8s} "
        f"{'in-row covered':>14s}"
    )
    lines = [
        f"Platform pose vs truth: {res.seeds} orchard(s) ({'small' if res.small else 'full'}); "
        "errors at in-row trajectory times; 1-sigma over all poses (and in-row only)",
        head,
        "-" * len(head),
    ]
    for s in res.stats:
        lines.append(
            f"{s.scenario:9s} {s.mode.value:8s} {s.n_surveys:3d} {s.median_m:9.3f} {s.p95_m:7.3f} "
            f"{s.yaw_median_deg:11.3f} {s.yaw_p95_deg:11.3f} {100 * s.within_1sigma:7.1f}% "
            f"{100 * s.within_1sigma_in_row:7.1f}% {100 * s.coverage:13.1f}%"
        )
    lines.append(
        "targets: offline median <= 0.15 m, p95 <= 0.5 m; online median <= 0.3 m, "
        "p95 <= 1.0 m; >= 95% of in-row time covered; 60-76% within 1 sigma"
    )
    for s in res.stats:
        if s.scenario != "all":
            continue
        med, p95 = TARGETS[s.mode]
        ok = {
            "median": s.median_m <= med,
            "p95": s.p95_m <= p95,
            "coverage": s.coverage >= TARGET_COVERAGE,
            "1-sigma": TARGET_WITHIN[0] <= s.within_1sigma <= TARGET_WITHIN[1],
        }
        lines.append(
            f"  {s.mode.value}: "
            + ", ".join(f"{k} {'met' if v else 'NOT met'}" for k, v in ok.items())
        )
    restarts = sum(r.n_restarts for r in res.runs if r.mode is Mode.ONLINE)
    lines.append(f"online filter restarts (localiser changed its mind): {restarts}")
    return "\n".join(lines)


def plot_poses(
    res: PosesResult, tree_xy: NDArray[np.float64], path: Path, orchard_seed: int = 0
) -> None:
    """True and estimated paths over the map (top) and error with std_m along time (bottom)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shown = []
    for scenario, seeds in POSE_SCENARIOS:
        off = [
            r
            for r in res.runs
            if r.scenario == scenario and r.orchard_seed == orchard_seed and r.seed == seeds[0]
        ]
        if off:
            shown.append((scenario, {r.mode: r for r in off}))
    if not shown:
        return
    fig, axes = plt.subplots(2, len(shown), figsize=(6 * len(shown), 10), squeeze=False)
    colours = {Mode.OFFLINE: "tab:blue", Mode.ONLINE: "tab:orange"}
    for c, (scenario, by_mode) in enumerate(shown):
        ax = axes[0, c]
        ax.scatter(tree_xy[:, 0], tree_xy[:, 1], s=3, c="0.6", label="map trees")
        any_run = next(iter(by_mode.values()))
        for mode, r in by_mode.items():
            ax.plot(
                r.xy[:, 0],
                r.xy[:, 1],
                ".",
                ms=1,
                color=colours[mode],
                label=f"{mode.value} estimate",
            )
        ax.plot(any_run.path_xy[:, 0], any_run.path_xy[:, 1], "k--", lw=0.8, label="true path")
        ax.set_aspect("equal")
        pad = 15.0
        ax.set_xlim(any_run.path_xy[:, 0].min() - pad, any_run.path_xy[:, 0].max() + pad)
        ax.set_ylim(any_run.path_xy[:, 1].min() - pad, any_run.path_xy[:, 1].max() + pad)
        ax.set_title(f"{scenario} (orchard {orchard_seed})")
        ax.legend(loc="best", fontsize=8, markerscale=8)
        ax = axes[1, c]
        t0 = (
            min(r.time[0] for r in by_mode.values() if r.time.size)
            if any(r.time.size for r in by_mode.values())
            else 0.0
        )
        for mode, r in by_mode.items():
            ax.plot(
                r.time - t0, r.error_m, "-", color=colours[mode], lw=1, label=f"{mode.value} error"
            )
            ax.plot(
                r.time - t0, r.std_m, "--", color=colours[mode], lw=1, label=f"{mode.value} std_m"
            )
        ax.set_xlabel("time (s)")
        ax.set_ylabel("position error (m)")
        ax.set_ylim(0, 1.0)
        ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    with atomic_path(path, overwrite=True) as tmp:
        fig.savefig(tmp, format="png", dpi=90)
    plt.close(fig)


def write_poses(res: PosesResult, out: Path, tree_xy: NDArray[np.float64]) -> str:
    """Write ``poses.txt``, ``poses.csv`` (pooled statistics) and ``poses.png``; the text."""
    text = format_poses(res)
    write_text(out / "poses.txt", text + "\n")
    rows = [
        "scenario,mode,n_surveys,median_m,p95_m,yaw_median_deg,yaw_p95_deg,within_1sigma,"
        "within_1sigma_in_row,coverage"
    ]
    for s in res.stats:
        rows.append(
            f"{s.scenario},{s.mode.value},{s.n_surveys},{s.median_m:.6f},{s.p95_m:.6f},"
            f"{s.yaw_median_deg:.6f},{s.yaw_p95_deg:.6f},{s.within_1sigma:.6f},"
            f"{s.within_1sigma_in_row:.6f},{s.coverage:.6f}"
        )
    write_text(out / "poses.csv", "\n".join(rows) + "\n")
    plot_poses(res, tree_xy, out / "poses.png")
    return text
