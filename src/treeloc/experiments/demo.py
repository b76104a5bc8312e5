"""The README's main job on a small built-in example: simulate, map, localise, score.

Everything goes through the same files and commands a user would use: a simulated map survey
and a repeat survey (another day, its own drifting odometry frame) are written as survey
folders, mapped to a GeoPackage, and the repeat is localised against the map, online and
offline. Only the scoring at the end reads ``truth/``.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from treeloc.experiments.truth import TruthKeys, assign_truth, read_truth_csv


def _matches(path: Path) -> dict[str, np.ndarray]:
    with path.open() as fh:
        rows = list(csv.DictReader(fh))
    return {k: np.array([float(r[k]) for r in rows]) for k in rows[0]} if rows else {}


def map_truth(map_path: Path, survey: Path) -> TruthKeys:
    """Truth keys of a map's trees, from the map's own survey's truth."""
    from treeloc.io.mapfile import read_map

    t = read_map(map_path).trees
    return assign_truth(
        t.x,
        t.y,
        t.time,
        read_truth_csv(survey / "truth" / "trees.csv"),
        read_truth_csv(survey / "truth" / "passes.csv"),
    )


def score_matches(matches: Path, query: Path, mkeys: TruthKeys) -> tuple[float, int]:
    """Correct ratio of MATCHES.csv against the query survey's truth; observations of no truth
    tree (false detections) count neither way, as trees missed by the segmentation (paper 4.4)."""
    m = _matches(matches)
    if not m:
        return float("nan"), 0
    q = assign_truth(
        m["x"],
        m["y"],
        m["time"],
        read_truth_csv(query / "truth" / "trees.csv"),
        read_truth_csv(query / "truth" / "passes.csv"),
    )
    tid = m["tree_id"].astype(np.int64)
    valid = q.tree_id >= 0
    ok = (q.tree_id == mkeys.tree_id[tid]) & (q.side == mkeys.side[tid])
    return float(ok[valid].mean()) if valid.any() else float("nan"), int(valid.sum())


def run_demo(out: Path, orchard_seed: int = 0, small: bool = True) -> str:
    from treeloc.app import run_localise, run_map
    from treeloc.config import Direction, Mode
    from treeloc.simulate import Scenario, simulate, summary, write_survey

    out.mkdir(parents=True, exist_ok=True)
    lines = []
    surveys = {}
    for scenario, seed in (("map", 0), ("repeat", 1)):
        folder = out / scenario
        # 15 Hz: the tiny orchard at a realistic scan density (the --small default, 6 Hz, is sparse)
        sim = simulate(
            Scenario(scenario),
            orchard_seed=orchard_seed,
            seed=seed,
            small=small,
            rate_hz=15.0 if small else None,
        )
        write_survey(folder, sim, overwrite=True)
        surveys[scenario] = folder
        lines.append(f"simulated {scenario}: " + summary(sim).replace("\n", "; "))
    map_path = out / "map.gpkg"
    lines.append(str(run_map(surveys["map"], map_path, overwrite=True)))
    mkeys = map_truth(map_path, surveys["map"])
    for mode in ("offline", "online"):
        matches = out / f"matches_{mode}.csv"
        lines.append(
            str(
                run_localise(
                    surveys["repeat"],
                    map_path,
                    matches,
                    mode=Mode(mode),
                    direction=Direction.KNOWN,
                    overwrite=True,
                )
            )
        )
        ratio, n = score_matches(matches, surveys["repeat"], mkeys)
        lines.append(
            f"  {mode}: {100 * ratio:.1f}% of {n} observed trees matched to the right map tree "
            "(truth)"
        )
    return "\n".join(lines)
