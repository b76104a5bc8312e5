"""The inventory experiment: map an orchard, then repeat surveys on later days with trees removed
and small trees planted in gaps; score plants, changes and history against the truth.

Changed days are simulated by editing the simulated orchard through the simulator's Python API
(:func:`simulate_with_changes`): the experiment's orchard has a few extra gaps on the surveyed
line from the start (trees gone before the map was made), and each later day removes trees and
plants small ones, cumulatively: the first day in the orchard's gaps, each later day where the
day before removed a tree. Only the scoring reads ``truth/``.

Scores (CONTRACT "Precise meanings": a plant is at its trunk, matched one-to-one with a true
trunk within 1.2 m):

- plants: recall (true trees seen by the map survey with a plant), duplicates (plants beyond
  the one matched, within 1.2 m of a true tree), false plants (within 1.2 m of none);
- changes of each update against that day's truth: a ``missing`` report is right when the plant
  is within 1.2 m of a tree removed that day, a ``new`` one when within 1.2 m of a tree planted
  that day; precision and recall of each;
- history: the survey's history rows over its detected trees and over the true trees its passes
  passed.
"""

from __future__ import annotations

import csv
import dataclasses
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any
from unittest import mock

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree

from treeloc.experiments.truth import read_truth_csv

if TYPE_CHECKING:
    from treeloc.app import UpdateSummary
    from treeloc.simulate.orchard import Orchard

__all__ = [
    "InventoryResult",
    "SurveyScore",
    "format_inventory",
    "plant_scores",
    "run_inventory",
    "simulate_with_changes",
]

#: CONTRACT: plants are matched one-to-one with true trunks within this distance
MATCH_RADIUS_M = 1.2


def _edit_orchard(orch: Orchard, gone: Sequence[int], planted: Sequence[int]) -> Orchard:
    """The orchard with trees ``gone`` removed and small trees planted at positions ``planted``
    (the simulator's :func:`~treeloc.simulate.orchard.edit_trees`: the same young tree on every
    day it stands)."""
    from treeloc.simulate.orchard import Changes, edit_trees

    return edit_trees(orch, Changes(tuple(gone), (False,) * len(gone), tuple(planted)))


@contextmanager
def _changed_orchard(
    gaps: Sequence[int], removed: Sequence[int], planted: Sequence[int]
) -> Iterator[None]:
    from treeloc.simulate import scenarios

    build, day = scenarios.build_orchard, scenarios.day_changes

    def built(*args: Any, **kwargs: Any) -> Orchard:
        return _edit_orchard(build(*args, **kwargs), gaps, [])

    def changed(orch: Orchard, rng: np.random.Generator) -> Orchard:
        return _edit_orchard(day(orch, rng), removed, planted)

    with (
        mock.patch.object(scenarios, "build_orchard", built),
        mock.patch.object(scenarios, "day_changes", changed),
    ):
        yield


def simulate_with_changes(
    outdir: Path,
    scenario: str,
    orchard_seed: int,
    seed: int,
    small: bool,
    gaps: Sequence[int] = (),
    removed: Sequence[int] = (),
    planted: Sequence[int] = (),
    rate_hz: float | None = None,
) -> Path:
    """Simulate and write one survey of an orchard with changed trees (ids = truth tree ids).

    ``gaps``: trees absent from every survey (the map's too); ``removed``, ``planted``: trees
    removed, and small trees planted at gap positions, on this (later) day; they apply to the
    surveys that are another day (``repeat``, ``reverse``, ``kidnap``).
    """
    from treeloc.simulate import Scenario, simulate, write_survey

    with _changed_orchard(gaps, removed, planted):
        sim = simulate(
            Scenario(scenario), orchard_seed=orchard_seed, seed=seed, small=small, rate_hz=rate_hz
        )
    return write_survey(outdir, sim, overwrite=True)


def plant_scores(
    plant_xy: NDArray[np.float64], truth_xy: NDArray[np.float64], radius: float = MATCH_RADIUS_M
) -> tuple[int, int, int]:
    """One-to-one matching of plants to true trunks within ``radius``.

    Returns
    -------
    matched, duplicates, false : int
        True trees with a plant; plants within ``radius`` of a true tree but not matched to
        one; plants within ``radius`` of none.
    """
    if len(plant_xy) == 0 or len(truth_xy) == 0:
        return 0, 0, len(plant_xy)
    kd = cKDTree(truth_xy)
    near = kd.query_ball_point(plant_xy, radius)
    rows, cols, cost = [], [], []
    for p, ts in enumerate(near):
        for t in ts:
            rows.append(t)
            cols.append(p)
            cost.append(float(np.hypot(*(plant_xy[p] - truth_xy[t]))))
    if not rows:
        return 0, 0, len(plant_xy)
    dense = np.full((len(truth_xy), len(plant_xy)), 1e9)
    dense[rows, cols] = cost
    r, c = linear_sum_assignment(dense)
    ok = dense[r, c] < 1e9
    matched = set(c[ok].tolist())
    has_near = np.array([len(ts) > 0 for ts in near])
    dup = int(sum(1 for p in range(len(plant_xy)) if p not in matched and has_near[p]))
    false = int(np.sum(~has_near))
    return int(ok.sum()), dup, false


@dataclass(frozen=True)
class SurveyScore:
    """One update's changes and history against its day's truth."""

    survey_id: int
    removed: int
    planted: int
    missing_reported: int
    missing_right: int
    new_reported: int
    new_right: int
    recorded: int
    detected: int
    truth_passed: int

    @property
    def missing_precision(self) -> float:
        return self.missing_right / self.missing_reported if self.missing_reported else float("nan")

    @property
    def missing_recall(self) -> float:
        return self.missing_right / self.removed if self.removed else float("nan")

    @property
    def new_precision(self) -> float:
        return self.new_right / self.new_reported if self.new_reported else float("nan")

    @property
    def new_recall(self) -> float:
        return self.new_right / self.planted if self.planted else float("nan")


@dataclass(frozen=True)
class InventoryResult:
    """Plants of each map and the scores of each update, over orchard seeds."""

    truth_trees: int
    matched: int
    duplicates: int
    false_plants: int
    plants: int
    surveys: list[SurveyScore]

    @property
    def recall(self) -> float:
        return self.matched / self.truth_trees if self.truth_trees else float("nan")

    def format(self) -> str:
        return format_inventory(self)

    def write(self, out: Path) -> None:
        """``inventory.txt`` (the table) and ``inventory.json`` (every count) under ``out``."""
        import json

        from treeloc.io.atomic import write_text

        write_text(out / "inventory.txt", self.format() + "\n")
        data = {
            f: getattr(self, f)
            for f in ("truth_trees", "matched", "duplicates", "false_plants", "plants")
        }
        data["surveys"] = [dataclasses.asdict(s) for s in self.surveys]
        write_text(out / "inventory.json", json.dumps(data, indent=1))


def _changes(path: Path) -> dict[str, NDArray[np.generic]]:
    with path.open() as fh:
        rows = list(csv.DictReader(fh))
    return (
        {k: np.array([r[k] for r in rows]) for k in ("plant_id", "status", "x", "y")}
        if rows
        else {}
    )


def _schedule(
    line_of: NDArray[np.int64],
    index: NDArray[np.int64],
    kind: NDArray[np.int64],
    line: int,
    n_days: int,
    k: int,
    rng: np.random.Generator,
    separation: int = 3,
) -> tuple[list[int], list[tuple[list[int], list[int]]]]:
    """Extra gaps, and per day the trees removed and the gaps planted so far (cumulative): the
    first day plants in gaps, each later day where the day before removed a tree.

    Changes are inner positions of ``line`` (not the two at each end), at least ``separation``
    positions from each other and from the orchard's own gaps, so each is a change of one tree.
    """
    on_line = np.flatnonzero(line_of == line)
    idx = index[on_line]
    inner = on_line[(idx >= 2) & (idx <= idx.max() - 2)]
    gaps0 = [int(i) for i in on_line if kind[i] == 2]
    present = [int(i) for i in inner if kind[i] == 0]  # grown trees are removed, not replants
    rng.shuffle(present)
    picks: list[int] = []
    for i in present:
        if all(abs(int(index[i]) - int(index[j])) >= separation for j in picks + gaps0):
            picks.append(i)
    inner_gaps = [i for i in gaps0 if i in set(inner.tolist())]
    need_gaps = max(0, k - len(inner_gaps))
    if len(picks) < need_gaps + n_days * k:
        raise ValueError(f"line {line} is too short for {n_days} days of {k} changes")
    extra = picks[:need_gaps]
    rest = picks[need_gaps:]
    gaps = (inner_gaps + extra)[:k]
    plan = []
    removed: list[int] = []
    planted: list[int] = []
    for d in range(n_days):
        # day 1 plants in the orchard's gaps, later days where the day before removed a tree
        planted = planted + (gaps if d == 0 else rest[(d - 1) * k : d * k])
        removed = removed + rest[d * k : (d + 1) * k]
        plan.append((list(removed), list(planted)))
    return extra, plan


def run_inventory(
    out: Path,
    seeds: int = 1,
    small: bool = False,
    n_days: int = 3,
    k: int = 3,
    say: Callable[[str], None] = print,
) -> InventoryResult:
    """Map each orchard, then ``n_days`` repeat surveys with ``k`` removals and ``k`` plantings
    each (module docstring); the files stay under ``out``."""
    from treeloc.app import run_map, run_update
    from treeloc.io.mapfile import read_map
    from treeloc.simulate import Scenario
    from treeloc.simulate.config import default_orchard_config
    from treeloc.simulate.orchard import build_orchard
    from treeloc.simulate.scenarios import scanned_alleys

    rate = 15.0 if small else None
    totals = [0, 0, 0, 0, 0]
    scores: list[SurveyScore] = []
    for seed in range(seeds):
        root = out / f"inventory-{seed}"
        root.mkdir(parents=True, exist_ok=True)
        ocfg = default_orchard_config(Scenario.MAP, small)
        orch = build_orchard(seed, ocfg, guarantee_kinds=small)
        line = scanned_alleys(ocfg.n_lines)[0] + 1  # the line a repeat survey scans
        t = orch.trees
        extra, plan = _schedule(
            t.line.astype(np.int64),
            t.index.astype(np.int64),
            t.kind.astype(np.int64),
            line,
            n_days,
            k,
            np.random.default_rng([seed, 0x1A7]),
            2 if small else 3,
        )
        map_dir = simulate_with_changes(
            root / "map", "map", seed, 0, small, gaps=extra, rate_hz=rate
        )
        gpkg = root / "map.gpkg"
        say(str(run_map(map_dir, gpkg, overwrite=True)))
        m = read_map(gpkg, history=False)
        truth = read_truth_csv(map_dir / "truth" / "trees.csv")
        seen = (truth["kind"] != "missing") & (truth["seen"] == "true")
        txy = np.column_stack([truth["x"], truth["y"]]).astype(np.float64)
        matched, dup, false = plant_scores(np.column_stack([m.plants.x, m.plants.y]), txy[seen])
        for j, v in enumerate((int(seen.sum()), matched, dup, false, len(m.plants))):
            totals[j] += v
        prev_removed: list[int] = []
        prev_planted: list[int] = []
        for day, (removed, planted) in enumerate(plan, start=1):
            q = simulate_with_changes(
                root / f"day{day}",
                "repeat",
                seed,
                day,
                small,
                gaps=extra,
                removed=removed,
                planted=planted,
                rate_hz=rate,
            )
            changes = root / f"changes{day}.csv"
            summary = run_update(gpkg, q, changes, overwrite=True)
            say(str(summary))
            ch = _changes(changes)
            rem_today = [i for i in removed if i not in prev_removed]
            pl_today = [i for i in planted if i not in prev_planted]
            scores.append(_score(summary.survey_id, ch, txy, rem_today, pl_today, summary, q))
            prev_removed, prev_planted = removed, planted
    return InventoryResult(totals[0], totals[1], totals[2], totals[3], totals[4], scores)


def _score(
    survey_id: int,
    ch: dict[str, NDArray[np.generic]],
    txy: NDArray[np.float64],
    removed: list[int],
    planted: list[int],
    summary: UpdateSummary,
    survey: Path,
) -> SurveyScore:
    def right(status: str, ids: list[int]) -> tuple[int, int]:
        if not ch:
            return 0, 0
        sel = ch["status"] == status
        xy = np.column_stack([ch["x"][sel], ch["y"][sel]]).astype(np.float64)
        if not ids or not len(xy):
            return int(sel.sum()), 0
        matched, _, _ = plant_scores(xy, txy[ids])
        return int(sel.sum()), matched

    mr, mok = right("missing", removed)
    nr, nok = right("new", planted)
    obs = read_truth_csv(survey / "truth" / "observations.csv")
    passed = int(np.sum(np.asarray(obs["kind"]) != "missing")) if obs else 0
    return SurveyScore(
        survey_id,
        len(removed),
        len(planted),
        mr,
        mok,
        nr,
        nok,
        summary.n_recorded,
        summary.n_observed,
        passed,
    )


def format_inventory(res: InventoryResult) -> str:
    """The experiment's table (targets of the inventory issue beside the measured numbers)."""
    n = max(res.truth_trees, 1)
    lines = [
        f"plants: {res.plants} plants for {res.truth_trees} true trees seen by the map survey",
        f"  recall      {100 * res.recall:6.2f}%   (target >= 99.5%)",
        f"  duplicates  {100 * res.duplicates / n:6.2f}%   ({res.duplicates}; target <= 0.5%)",
        f"  false       {100 * res.false_plants / n:6.2f}%   ({res.false_plants}; target <= 0.5%)",
        "",
        "survey  removed  missing reported/right  planted  new reported/right  history/detected  "
        "history/passed",
    ]
    for s in res.surveys:
        lines.append(
            f"{s.survey_id:6d}  {s.removed:7d}  {s.missing_reported:8d}/{s.missing_right:<5d}      "
            "  "
            f"{s.planted:7d}  {s.new_reported:8d}/{s.new_right:<5d}    "
            f"{100 * s.recorded / max(s.detected, 1):7.1f}%"
            f"          {100 * s.recorded / max(s.truth_passed, 1):6.1f}%"
        )
    tot = lambda f: sum(getattr(s, f) for s in res.surveys)  # noqa: E731
    mp = tot("missing_right") / max(tot("missing_reported"), 1)
    mrc = tot("missing_right") / max(tot("removed"), 1)
    npr = tot("new_right") / max(tot("new_reported"), 1)
    nrc = tot("new_right") / max(tot("planted"), 1)
    worst = min((100 * s.recorded / max(s.detected, 1) for s in res.surveys), default=float("nan"))
    lines += [
        "",
        f"missing: precision {100 * mp:.1f}%, recall {100 * mrc:.1f}%; new: precision "
        f"{100 * npr:.1f}%, recall {100 * nrc:.1f}%"
        " (target: 100% each)",
        f"history: {worst:.1f}% of a survey's detected trees at worst (target >= 95%)",
    ]
    return "\n".join(lines)
