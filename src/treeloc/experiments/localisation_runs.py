"""Localisation experiments on simulated surveys (paper 4.1, 4.3, 4.4): the CLI's
``treeloc experiment table2|fig11|fig12|calibration|reverse|localisation``.

Every survey is simulated (:func:`treeloc.simulate.simulate`) and mapped by the real pipeline
(:func:`treeloc.pipeline.map_survey`); :func:`survey_rows` turns the pipeline's row passes into
:class:`~treeloc.experiments.perturb.RowObservation` with truth from the simulator:

* truth tree of a detected tree: the majority truth id of the pass's points whose slice lies in
  the tree's slice range (points of no tree ignored; ``-1`` if fewer than ``MIN_TRUTH_POINTS``);
* row side key of a pass: ``line * 2 + (side == "right")`` of the truth pass overlapping it most
  in time (``-(1 + row_id)`` if none: such a row matches nothing).

Surveys per orchard seed ``k`` (``seeds`` orchards, ``k = 0 .. seeds-1``): the map
(``Scenario.MAP``, seed 0) and three repeat surveys (``Scenario.REPEAT``, seeds 1, 2, 3: the
paper's d2-d4, another day each, the two sides of one line in a drifting odometry frame);
``reverse`` and ``kidnap`` surveys use seed 1. Mapped rows are cached in-process and on disk
under ``out/rows_cache`` (keyed by scenario, orchard, seed, size, the pipeline config, treeloc's
version and a hash of
its sources).
"""

from __future__ import annotations

import hashlib
import pickle
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from treeloc.config import DirectionModel
    from treeloc.likelihood import MatchLikelihood
    from treeloc.pipeline import SurveyTrees
    from treeloc.simulate import Simulation

from treeloc.experiments.perturb import (
    MapStates,
    Query,
    RowObservation,
    map_states,
    query_from_rows,
)
from treeloc.experiments.sequences import (
    PAPER_TABLE2,
    TABLE2_LENGTHS,
    dtw_sequence_matching,
    format_table2,
    table2,
)
from treeloc.experiments.truth import majority_label
from treeloc.io.atomic import write_bytes, write_text

__all__ = [
    "MIN_TRUTH_POINTS",
    "REPEAT_SEEDS",
    "load_rows",
    "CalibrationResult",
    "Fig11Result",
    "Fig12Result",
    "Table2Result",
    "VariantsResult",
    "run_calibration",
    "run_fig11",
    "run_fig12",
    "run_localisation",
    "run_reverse",
    "run_table2",
    "survey_rows",
]

Say = Callable[[str], None]

#: fewest labelled points for a detected tree to get a truth id
MIN_TRUTH_POINTS = 5
#: simulator seeds of the repeat surveys (paper d2-d4)
REPEAT_SEEDS = (1, 2, 3)

#: per orchard: (orchard seed, map rows, query rows of each query survey)
SurveySet = tuple[int, list[RowObservation], list[list[RowObservation]]]

_ROWS_CACHE: dict[tuple, list[RowObservation]] = {}


def _side_keys(passes: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    t0 = np.asarray(passes["t_start"], dtype=np.float64)
    t1 = np.asarray(passes["t_end"], dtype=np.float64)
    keys = np.asarray(passes["line"]).astype(np.int64) * 2 + (np.asarray(passes["side"]) == "right")
    return t0, t1, keys.astype(np.int64)


def survey_rows(sim: Simulation, result: SurveyTrees) -> list[RowObservation]:
    """One :class:`RowObservation` per row pass of a mapped simulated survey.

    Parameters
    ----------
    sim : treeloc.simulate.Simulation
        The simulated survey (its truth is read here, never by the pipeline).
    result : treeloc.pipeline.SurveyTrees
        ``map_survey(sim.survey)``.

    Returns
    -------
    list of RowObservation
        In pass (time) order; passes without trees are left out. ``heights``/``volumes`` are
        the pass's slice features (scanning order), ``starts``/``stops`` its trees' slice
        ranges, ``truth_ids`` the point-majority truth trees, ``row_key`` the truth side key,
        ``gear`` the pass's gear.
    """
    labels_all = np.asarray(sim.truth.point_tree_id).astype(np.int64)
    t0, t1, keys = _side_keys(sim.truth.passes)
    trees = result.trees
    out: list[RowObservation] = []
    for p in result.passes:
        sel = np.flatnonzero(trees.row_id == p.row.row_id)
        if sel.size == 0:
            continue
        starts = trees.slice_start[sel]
        stops = trees.slice_stop[sel]
        labels = labels_all[p.point_index]
        ps = p.point_slice
        ok = (ps >= 0) & (labels >= 0)
        ps, labels = ps[ok], labels[ok]
        k_of = np.searchsorted(starts, ps, side="right") - 1  # tree whose range may hold it
        inside = (k_of >= 0) & (ps < stops[np.clip(k_of, 0, None)])
        truth = majority_label(
            k_of[inside], labels[inside], sel.size, MIN_TRUTH_POINTS, of_total=True
        )
        over = np.minimum(t1, p.row.t_end) - np.maximum(t0, p.row.t_start)
        key = (
            int(keys[np.argmax(over)]) if over.size and over.max() > 0 else -(1 + int(p.row.row_id))
        )
        out.append(
            RowObservation(
                heights=p.features.height,
                volumes=p.features.volume,
                starts=starts,
                stops=stops,
                truth_ids=truth,
                row_key=key,
                gear=int(p.row.gear),
            )
        )
    return out


def _code_version() -> str:
    """treeloc's version and a hash of its sources: a cache made by other code is never reused."""
    import treeloc

    h = hashlib.sha1(treeloc.__version__.encode())
    for f in sorted(Path(treeloc.__file__).parent.rglob("*.py")):
        h.update(f.read_bytes())
    return h.hexdigest()


def load_rows(
    scenario: str,
    orchard_seed: int,
    seed: int,
    small: bool,
    cache_dir: Path | None = None,
    say: Say | None = None,
    trees: str = "simple",
) -> list[RowObservation]:
    """Simulate, map and convert one survey (cached in-process and, given ``cache_dir``, on
    disk); ``trees`` is the simulator's tree model (``simple`` or ``individual``)."""
    from treeloc.config import TreelocConfig
    from treeloc.pipeline import map_survey
    from treeloc.simulate import Scenario, simulate
    from treeloc.simulate.config import TreeModelName, default_orchard_config

    cfg = TreelocConfig()
    cfg_hash = hashlib.sha1((cfg.model_dump_json() + _code_version()).encode()).hexdigest()[:10]
    trees = TreeModelName(trees).value
    key = (str(scenario), int(orchard_seed), int(seed), bool(small), cfg_hash, trees)
    if key in _ROWS_CACHE:
        return _ROWS_CACHE[key]
    path = None
    if cache_dir is not None:
        path = Path(cache_dir) / (
            f"{key[0]}_o{key[1]}_s{key[2]}_{'small' if small else 'full'}_{cfg_hash}"
            + ("" if trees == "simple" else f"_{trees}")
            + ".pkl"
        )
        if path.exists():
            rows = pickle.loads(path.read_bytes())
            _ROWS_CACHE[key] = rows
            return rows
    ocfg = default_orchard_config(Scenario(scenario), small, trees)
    sim = simulate(
        Scenario(scenario), orchard_seed=orchard_seed, seed=seed, small=small, orchard_config=ocfg
    )
    rows = survey_rows(sim, map_survey(sim.survey, cfg))
    if say is not None:
        n = sum(r.n_trees for r in rows)
        lab = sum(int((r.truth_ids >= 0).sum()) for r in rows)
        say(
            f"  {scenario} orchard {orchard_seed} seed {seed}: {len(rows)} row passes, {n} trees "
            f"({lab} with truth)"
        )
    _ROWS_CACHE[key] = rows
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        write_bytes(path, pickle.dumps(rows))
    return rows


def _surveys(
    seeds: int,
    small: bool,
    cache: Path | None,
    say: Say | None,
    scenario: str = "repeat",
    query_seeds: Sequence[int] = REPEAT_SEEDS,
    trees: str = "simple",
) -> list[tuple[int, list[RowObservation], list[list[RowObservation]]]]:
    """Per orchard seed: (k, map rows, [query rows of each query survey])."""
    out_list = []
    for k in range(int(seeds)):
        m = load_rows("map", k, 0, small, cache, say, trees)
        qs = [load_rows(scenario, k, s, small, cache, say, trees) for s in query_seeds]
        out_list.append((k, m, qs))
    return out_list


def _pct(x: float) -> str:
    return "  nan" if not np.isfinite(x) else f"{100 * x:6.2f}"


# --- Table 2 ----------------------------------------------------------------------------------


def _scorable_windows(query: Query, n: int) -> int:
    total = 0
    bounds = np.append(query.row_starts, query.n_observations)
    sc = query.scorable.astype(np.int64)
    for lo, hi in zip(bounds[:-1], bounds[1:], strict=True):
        if hi - lo >= n:
            c = np.convolve(sc[lo:hi], np.ones(n, dtype=np.int64), mode="valid")
            total += int((c == n).sum())
    return total


@dataclass(frozen=True)
class Table2Result:
    """Table 2: correct match ratio (0-1) per descriptor and sequence length, pooled."""

    pooled: dict
    seeds: int
    dtw_max_windows: int
    trees: str = "simple"

    def format(self) -> str:
        text = format_table2(self.pooled)
        return text + (
            f"\n(orchards {self.seeds}, repeat surveys {len(REPEAT_SEEDS)} each; dtw on "
            f"<= {self.dtw_max_windows} windows per length per orchard; {self.trees} trees)"
        )

    def write(self, out: Path) -> None:
        write_text(out / "table2.txt", self.format() + "\n")
        lines = ["descriptor,length,ours,paper"]
        for d, per in self.pooled.items():
            name = d.value if hasattr(d, "value") else str(d)
            for n, v in sorted(per.items()):
                p = PAPER_TABLE2.get(d, {}).get(n, "") if d != "dtw" else ""
                lines.append(f"{name},{n},{100 * v:.4f},{p}")
        write_text(out / "table2.csv", "\n".join(lines) + "\n")


def run_table2(
    seeds: int,
    small: bool,
    cache: Path | None = None,
    say: Say | None = None,
    dtw_max_windows: int = 40,
    trees: str = "simple",
) -> Table2Result:
    """Table 2: exhaustive sequence matching per descriptor and length, pooled over orchards
    (weighted by scorable windows), plus the DTW baseline (a seeded subset of windows)."""
    data = _surveys(seeds, small, cache, say, trees=trees)
    sums: dict = {}
    weights: dict = {}
    for _k, m, qs in data:
        query = query_from_rows(m, [r for q in qs for r in q])
        res: dict[Any, dict[int, float]] = dict(table2(m, query))
        res["dtw"] = dtw_sequence_matching(
            m, query, TABLE2_LENGTHS, max_windows=dtw_max_windows, seed=_k
        )
        for desc, per_len in res.items():
            for n, v in per_len.items():
                w = (
                    _scorable_windows(query, n)
                    if desc != "dtw"
                    else min(dtw_max_windows, max(_scorable_windows(query, n), 1))
                )
                if np.isfinite(v) and w > 0:
                    sums.setdefault(desc, {}).setdefault(n, 0.0)
                    weights.setdefault(desc, {}).setdefault(n, 0)
                    sums[desc][n] += v * w
                    weights[desc][n] += w
    pooled = {d: {n: sums[d][n] / weights[d][n] for n in sums[d]} for d in sums}
    for d in list(PAPER_TABLE2) + ["dtw"]:
        pooled.setdefault(d, {})
    return Table2Result(pooled, int(seeds), int(dtw_max_windows), str(trees))


# --- Fig. 11 ----------------------------------------------------------------------------------


def _self_similarity(data: list[SurveySet]) -> tuple[np.ndarray, np.ndarray]:
    from treeloc.experiments.localisation import self_similarity

    same, diff = [], []
    for k, m, qs in data:
        for j, q in enumerate(qs):
            s, d = self_similarity(m, q, seed=1000 * k + j, max_different=50_000)
            same.append(s)
            diff.append(d)
    return np.concatenate(same), np.concatenate(diff)


@dataclass(frozen=True)
class Fig11Result:
    """Fig. 11 (and Fig. 8): same-tree and different-tree Eq. 2 differences."""

    same: np.ndarray
    different: np.ndarray
    seeds: int

    def format(self) -> str:
        from treeloc.likelihood import calibrate, default_match_likelihood

        same, diff = self.same, self.different
        lik = calibrate(same, diff)
        q = [0.1, 0.5, 0.9]
        med = np.array([np.median(same)])
        return (
            f"Fig. 11 (Eq. 2, RAW scale: metres summed over slices), {self.seeds} orchard(s) x "
            f"{len(REPEAT_SEEDS)} repeat surveys\n"
            f"  same tree      n={same.size:7d}  quantiles 10/50/90%: "
            + " ".join(f"{v:7.2f}" for v in np.quantile(same, q))
            + "\n"
            f"  different tree n={diff.size:7d}  quantiles 10/50/90%: "
            + " ".join(f"{v:7.2f}" for v in np.quantile(diff, q))
            + "\n"
            f"  P(different < median same) = {float(np.mean(diff < np.median(same))):.4f}\n"
            "  default (paper noise model) L(d) at the same-tree median: "
            f"{float(default_match_likelihood()(med)[0]):.3f}"
            f"; truth-calibrated: {float(lik(med)[0]):.3f}"
        )

    def write(self, out: Path) -> None:
        import io

        from treeloc.experiments.localisation import plot_self_similarity
        from treeloc.likelihood import calibrate

        plot_self_similarity(
            self.same, self.different, out / "fig11.png", calibrate(self.same, self.different)
        )
        write_text(out / "fig11.txt", self.format() + "\n")
        buf = io.BytesIO()
        np.savez_compressed(buf, same=self.same, different=self.different)
        write_bytes(out / "fig11_differences.npz", buf.getvalue())


def run_fig11(
    seeds: int,
    small: bool,
    cache: Path | None = None,
    say: Say | None = None,
    trees: str = "simple",
) -> Fig11Result:
    """Fig. 11 (and Fig. 8): same-tree vs different-tree Eq. 2 differences, map vs repeats."""
    same, diff = _self_similarity(_surveys(seeds, small, cache, say, trees=trees))
    return Fig11Result(same, diff, int(seeds))


# --- calibration ------------------------------------------------------------------------------


def _ratio(query: Query, best: np.ndarray) -> tuple[float, int]:
    n = int(query.scorable.sum())
    return (query.correct_ratio(best), n)


def _pool(vals: Sequence[tuple[float, int]]) -> float:
    v = [(r, n) for r, n in vals if np.isfinite(r) and n > 0]
    if not v:
        return float("nan")
    return float(sum(r * n for r, n in v) / sum(n for _r, n in v))


@dataclass(frozen=True)
class CalibrationResult:
    """Correct ratios (ratio, n) per likelihood and variant; notes on failed self-calibrations."""

    results: dict[str, dict[str, list[tuple[float, int]]]]
    notes: list[str]
    seeds: int

    def format(self) -> str:
        head = f"{'likelihood':18s} {'offline directed %':>19s} {'online directed %':>18s}"
        text = [
            f"Calibration: correct ratio on {self.seeds} orchard(s) x {len(REPEAT_SEEDS)} repeat "
            "surveys (pooled)",
            head,
            "-" * len(head),
        ]
        for name, per in self.results.items():
            text.append(
                f"{name:18s} {_pct(_pool(per['offline_directed'])):>19s} "
                f"{_pct(_pool(per['online_directed'])):>18s}"
            )
        text += self.notes
        text.append(
            "truth-calibrated: "
            + ("leave-one-orchard-out" if self.seeds > 1 else "same orchard (oracle)")
        )
        return "\n".join(text)

    def write(self, out: Path) -> None:
        write_text(out / "calibration.txt", self.format() + "\n")


def run_calibration(
    seeds: int,
    small: bool,
    cache: Path | None = None,
    say: Say | None = None,
    trees: str = "simple",
) -> CalibrationResult:
    """Default (paper noise model) vs truth-calibrated (same-tree differences of Fig. 11,
    leave-one-orchard-out when there are >= 2 orchards, else the same orchard: an oracle) vs
    self-calibrated (:func:`treeloc.calibration.self_calibrate`, no truth, per repeat survey)
    likelihood: offline and online directed correct ratio on the repeat surveys."""
    from treeloc.calibration import self_calibrate
    from treeloc.experiments.localisation import Variant, localise_variant
    from treeloc.likelihood import calibrate, default_match_likelihood

    data = _surveys(seeds, small, cache, say, trees=trees)
    per_orchard_same = {k: _self_similarity([(k, m, qs)])[0] for k, m, qs in data}
    results: dict[str, dict[str, list[tuple[float, int]]]] = {}
    lines = []
    for k, m, qs in data:
        states = map_states(m)
        others = [per_orchard_same[j] for j in per_orchard_same if j != k]
        truth_lik = calibrate(np.concatenate(others) if others else per_orchard_same[k])
        for j, q in enumerate(qs):
            query = query_from_rows(m, q)
            liks = {"default": default_match_likelihood(), "truth-calibrated": truth_lik}
            try:
                liks["self-calibrated"] = self_calibrate(
                    query.heights, states.heights, states.row_starts
                ).likelihood
            except ValueError as e:
                lines.append(
                    f"  orchard {k} repeat {REPEAT_SEEDS[j]}: self-calibration failed ({e})"
                )
            for name, lik in liks.items():
                for v in (Variant.OFFLINE_DIRECTED, Variant.ONLINE_DIRECTED):
                    best = localise_variant(v, states, query, lik)
                    results.setdefault(name, {}).setdefault(v.value, []).append(_ratio(query, best))
    return CalibrationResult(results, lines, len(data))


# --- Fig. 12 ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Fig12Result:
    """Fig. 12: one row per (orchard, survey, panel, level, repeat, variant)."""

    table: list[dict]

    def format(self) -> str:
        return _format_fig12(self.table)

    def write(self, out: Path) -> None:
        from treeloc.experiments.localisation import plot_fig12, write_table_csv

        plot_fig12(self.table, out / "fig12.png")
        write_table_csv(self.table, out / "fig12.csv")
        write_text(out / "fig12.txt", self.format() + "\n")


def run_fig12(
    seeds: int,
    small: bool,
    cache: Path | None = None,
    say: Say | None = None,
    repeats: int = 2,
    trees: str = "simple",
) -> Fig12Result:
    """Fig. 12 panels a-d: (a) per real repeat survey with injected segmentation errors,
    (b-d) synthesised from the map rows; four HMM variants plus sequence matching and DTW."""
    from treeloc.experiments.localisation import DEFAULT_VARIANTS, Panel, fig12

    data = _surveys(seeds, small, cache, say, trees=trees)
    table: list[dict] = []
    for k, m, qs in data:
        for j, q in enumerate(qs):
            rows = fig12(
                m,
                q,
                panels=(Panel.REAL_SEGMENTATION,),
                repeats=1,
                rng_seed=1000 * k + j,
                variants=DEFAULT_VARIANTS,
            )
            for r in rows:
                r["orchard"] = k
                r["survey"] = f"repeat{REPEAT_SEEDS[j]}"
            table += rows
        rows = fig12(
            m,
            None,
            panels=tuple(p for p in Panel if p is not Panel.REAL_SEGMENTATION),
            repeats=repeats,
            rng_seed=1000 * k + 99,
        )
        for r in rows:
            r["orchard"] = k
            r["survey"] = "synthesised"
        table += rows
    return Fig12Result(table)


def _format_fig12(table: list[dict]) -> str:
    from treeloc.experiments.localisation import Panel

    variants = list(dict.fromkeys(r["variant"] for r in table))
    abbrev = {
        "offline_directed": "off_d",
        "offline_undirected": "off_u",
        "online_directed": "on_d",
        "online_undirected": "on_u",
        "sequence_matching": "seq",
        "dtw": "dtw",
        "dtw_raw_pass": "dtw_rp",
    }
    short = {v: abbrev.get(v, v[:6]) for v in variants}
    lines = [
        "Fig. 12: mean correct ratio (%) per panel and level; columns: "
        + ", ".join(f"{short[v]}={v}" for v in variants)
    ]
    for p in dict.fromkeys(r["panel"] for r in table):
        lines.append(f"  {p}")
        lines.append("    level " + " ".join(f"{short[v]:>6s}" for v in variants))
        for lv in sorted({r["level"] for r in table if r["panel"] == p}):
            cells = []
            for v in variants:
                x = [
                    r["ratio"]
                    for r in table
                    if r["panel"] == p and r["level"] == lv and r["variant"] == v
                ]
                cells.append(_pct(float(np.nanmean(x))) if x else "     -")
            lines.append(f"    {lv:5.2f} " + " ".join(cells))
    a0 = [r for r in table if r["panel"] == Panel.REAL_SEGMENTATION.value and r["level"] == 0.0]

    def pooled(v: str) -> float:
        return _pool([(r["ratio"], r["n_scorable"]) for r in a0 if r["variant"] == v])

    off, on = pooled("offline_directed"), pooled("online_directed")
    lines.append(
        f"targets on the real repeat surveys at 0 injected error: offline directed {_pct(off)}% "
        "(>= 98: "
        f"{'met' if off >= 0.98 else 'NOT met'}), online directed {_pct(on)}% (>= 90: "
        f"{'met' if on >= 0.90 else 'NOT met'})"
    )
    return "\n".join(lines)


# --- reverse gear and end-to-end --------------------------------------------------------------


def _localise(
    states: MapStates,
    query: Query,
    lik: MatchLikelihood,
    direction: DirectionModel,
    gear: np.ndarray | None,
    online: bool,
) -> np.ndarray:
    from treeloc.config import LocaliserConfig, Mode
    from treeloc.localise import localise

    mode = Mode.ONLINE if online else Mode.OFFLINE
    cfg = LocaliserConfig(direction=direction)
    return localise(
        mode, states.heights, states.row_starts, query.heights, lik, cfg, gear=gear
    ).tree


@dataclass(frozen=True)
class VariantsResult:
    """Correct ratio (ratio, n) per variant, and a per-survey row of cells."""

    name: str
    title: str
    variants: list[str]
    results: dict[str, list[tuple[float, int]]]
    per_rows: list[str]

    def format(self) -> str:
        names = self.variants
        short = [n.replace("offline ", "off ").replace("online ", "on ") for n in names]
        lines = [
            self.title,
            "  correct ratio (%), columns: " + ", ".join(names),
            " " * 33 + " ".join(f"{s[:10]:>10s}" for s in short),
        ]
        lines += self.per_rows
        lines.append(
            "  pooled"
            + " " * 26
            + " ".join(f"{_pct(_pool(self.results.get(n, []))):>10s}" for n in names)
        )
        return "\n".join(lines)

    def write(self, out: Path) -> None:
        write_text(out / f"{self.name}.txt", self.format() + "\n")


def _run_variants(
    data: list[tuple[int, list[RowObservation], list[list[RowObservation]], list[str]]],
    variants: dict[str, tuple[DirectionModel, bool, bool]],
    title: str,
    name: str,
) -> VariantsResult:
    from treeloc.likelihood import default_match_likelihood

    lik = default_match_likelihood()
    res: dict[str, list[tuple[float, int]]] = {}
    per_rows = []
    for k, m, qs, labels in data:
        states = map_states(m)
        for q, label in zip(qs, labels, strict=True):
            if not q:
                per_rows.append(f"  orchard {k} {label}: no trees found")
                continue
            query = query_from_rows(m, q)
            cells = []
            for variant, (direction, use_gear, online) in variants.items():
                gear = query.gear.astype(np.int64) if use_gear else None
                r = _ratio(query, _localise(states, query, lik, direction, gear, online))
                res.setdefault(variant, []).append(r)
                cells.append(_pct(r[0]))
            per_rows.append(
                f"  orchard {k} {label:9s} (n={int(query.scorable.sum()):4d}) "
                + " ".join(f"{c:>10s}" for c in cells)
            )
    return VariantsResult(name, title, list(variants), res, per_rows)


def run_reverse(
    seeds: int,
    small: bool,
    cache: Path | None = None,
    say: Say | None = None,
    trees: str = "simple",
) -> VariantsResult:
    """Reverse-gear surveys: MIRRORED with the known gear vs the paper's UNDIRECTED vs MIRRORED
    without gear, offline and online; per orchard the ``reverse`` survey (one side of a line in
    reverse gear) and the ``stopreverse`` one (forward along a side, a stop, back along the
    same side in reverse gear, the vehicle keeping its heading)."""
    from treeloc.localise import DirectionModel as D

    data = []
    for k in range(int(seeds)):
        m = load_rows("map", k, 0, small, cache, say, trees)
        qs = [
            load_rows(name, k, 1, small, cache, say, trees) for name in ("reverse", "stopreverse")
        ]
        data.append((k, m, qs, ["reverse", "stoprev"]))
    variants = {}
    for online in (False, True):
        w = "online" if online else "offline"
        variants[f"{w} mirrored+gear"] = (D.MIRRORED, True, online)
        variants[f"{w} undirected"] = (D.UNDIRECTED, False, online)
        variants[f"{w} mirrored"] = (D.MIRRORED, False, online)
    return _run_variants(
        data,
        variants,
        f"Reverse gear: {seeds} orchard(s), a reverse and a stop-reverse survey each",
        "reverse",
    )


def run_localisation(
    seeds: int,
    small: bool,
    cache: Path | None = None,
    say: Say | None = None,
    trees: str = "simple",
) -> VariantsResult:
    """End to end: repeat (seeds 1-3) and kidnap (seed 1) surveys localised offline / online,
    directed (MIRRORED with the known gear) and undirected (paper's UNDIRECTED)."""
    from treeloc.localise import DirectionModel as D

    data = []
    for k in range(int(seeds)):
        m = load_rows("map", k, 0, small, cache, say, trees)
        qs = [load_rows("repeat", k, s, small, cache, say, trees) for s in REPEAT_SEEDS]
        qs.append(load_rows("kidnap", k, 1, small, cache, say, trees))
        data.append((k, m, qs, [f"repeat{s}" for s in REPEAT_SEEDS] + ["kidnap1"]))
    variants = {
        "offline directed": (D.MIRRORED, True, False),
        "offline undirected": (D.UNDIRECTED, False, False),
        "online directed": (D.MIRRORED, True, True),
        "online undirected": (D.UNDIRECTED, False, True),
    }
    return _run_variants(
        data, variants, f"Localisation end to end: {seeds} orchard(s)", "localisation"
    )
