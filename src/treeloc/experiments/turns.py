"""Turn-aware row transitions vs the paper's even spread (``treeloc experiment turns``).

For each orchard seed ``k`` the map survey (``Scenario.MAP``, seed 0) is mapped by the real
pipeline and becomes a map (its trees, their trunks and its passes' headings); repeat surveys
(``Scenario.REPEAT``, seeds 1-3: a line's two sides joined by a U-turn, another day, a drifting
odometry frame) and kidnapped surveys (``Scenario.KIDNAP``, seeds 1-3: starting mid-row,
U-turning into another alley) are mapped the same way and localised against it, always from a
kidnapped start (uniform prior over the map), with the mirrored model:

* transitions PAPER (the row-end mass spread over every row entry) and TURN (the turn's
  odometry in the query's own frame against the map's trunks, :mod:`treeloc.localise`);
* online (filtering) and offline (smoothing); direction of travel known (the gear of each
  pass) and unknown (both directions open: along one pass the other side of the same line
  driven in reverse gear sees the same trees in the same order; only a turn's odometry tells
  the two apart, so online the first pass of a kidnapped start stays ambiguous).

Correctness is that of the other localisation experiments (truth tree and row side agree,
:func:`treeloc.experiments.perturb.query_from_rows`). Reported per variant, pooled over all
surveys: the correct ratio of the first 5 trees after each turn (the first trees of every pass
but the first), over whole surveys, over whole surveys but their first 5 trees (``trees 6-``:
a kidnapped start cannot know its tree from one or two observations), and at the kidnapped
start (the first 5 trees of each survey, and trees 6-10).
"""

from __future__ import annotations

import hashlib
import pickle
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, cast

import numpy as np

from treeloc.config import Direction, Mode, Transitions
from treeloc.experiments.perturb import RowObservation, map_states, query_from_rows
from treeloc.io.atomic import write_bytes, write_text

if TYPE_CHECKING:
    from treeloc.localise import MapGeometry, Turn

__all__ = [
    "AFTER_TURN",
    "MappedSurvey",
    "TurnsResult",
    "TurnVariant",
    "VARIANTS",
    "load_mapped",
    "run_turns",
    "score_turns",
]

Say = Callable[[str], None]

#: trees after each turn (and at the start) that are scored separately
AFTER_TURN = 5
#: simulator seeds of the query surveys, per scenario
QUERY_SEEDS = {"repeat": (1, 2, 3), "kidnap": (1, 2, 3)}


@dataclass(frozen=True)
class TurnVariant:
    """One localisation variant of the experiment."""

    transitions: Transitions
    mode: Mode
    direction: Direction

    @property
    def name(self) -> str:
        d = "" if self.direction is Direction.KNOWN else " dir-unknown"
        return f"{self.mode.value} {self.transitions.value}{d}"


VARIANTS: tuple[TurnVariant, ...] = tuple(
    TurnVariant(tr, mode, Direction.KNOWN)
    for mode in (Mode.ONLINE, Mode.OFFLINE)
    for tr in (Transitions.PAPER, Transitions.TURN)
) + tuple(
    TurnVariant(tr, mode, Direction.UNKNOWN)
    for mode in (Mode.ONLINE, Mode.OFFLINE)
    for tr in (Transitions.PAPER, Transitions.TURN)
)


@dataclass(frozen=True)
class MappedSurvey:
    """What the experiment keeps of one mapped simulated survey (picklable, compact).

    Attributes
    ----------
    rows : list of RowObservation
        The passes with trees (:func:`treeloc.experiments.localisation_runs.survey_rows`): their
        signatures, truth ids and row side keys.
    pass_id : (K,) int64
        Row pass of each tree, in observation order.
    trunk_xy : (K, 2) float64
        Trunk estimate of each tree in the survey's own frame (relative to its origin).
    heading : dict pass id -> float
        Heading (yaw) of each pass in the survey's own frame, radians.
    gear : (K,) int64
        Gear of each tree's pass.
    tree_yaw : (K,) float64, optional
        The vehicle's yaw where its pass passed each tree
        (:func:`treeloc.localise.survey_tree_yaw`), as the pipeline's turns use it; None: the
        pass headings stand in.
    """

    rows: list[RowObservation]
    pass_id: np.ndarray
    trunk_xy: np.ndarray
    heading: dict[int, float]
    gear: np.ndarray
    tree_yaw: np.ndarray | None = None

    @property
    def row_starts(self) -> np.ndarray:
        """(R,) first tree of each pass with trees."""
        r = self.pass_id
        return np.flatnonzero(np.concatenate([[True], r[1:] != r[:-1]])).astype(np.int64)

    def geometry(self) -> MapGeometry:
        """The :class:`~treeloc.localise.MapGeometry` of this survey used as a map."""
        from treeloc.localise import MapGeometry

        yaw = np.array([self.heading[int(p)] for p in self.pass_id[self.row_starts]])
        return MapGeometry(self.trunk_xy, yaw, self.tree_yaw)

    def turns(self) -> list[Turn | None]:
        """Per tree: the :class:`~treeloc.localise.Turn` into it, or None (:func:`tree_turns`)."""
        from treeloc.localise import tree_turns

        heading = self.heading if self.tree_yaw is None else self.tree_yaw
        return tree_turns(self.pass_id, self.trunk_xy[:, 0], self.trunk_xy[:, 1], heading)

    def advances(self) -> np.ndarray:
        """Per tree: the odometry along its pass from the previous tree (:func:`tree_advances`)."""
        from treeloc.localise import tree_advances

        heading = self.heading if self.tree_yaw is None else self.tree_yaw
        return tree_advances(self.pass_id, self.trunk_xy[:, 0], self.trunk_xy[:, 1], heading)


def _cache_key(scenario: str, orchard_seed: int, seed: int, small: bool) -> str:
    from treeloc.config import TreelocConfig
    from treeloc.experiments.localisation_runs import _code_version

    h = hashlib.sha1((TreelocConfig().model_dump_json() + _code_version()).encode()).hexdigest()
    return f"turns_{scenario}_o{orchard_seed}_s{seed}_{'small' if small else 'full'}_{h[:10]}"


def load_mapped(
    scenario: str,
    orchard_seed: int,
    seed: int,
    small: bool,
    cache: Path | None = None,
    say: Say | None = None,
) -> MappedSurvey:
    """Simulate and map one survey (cached on disk under ``cache`` when given)."""
    from treeloc.config import TreelocConfig
    from treeloc.experiments.localisation_runs import survey_rows
    from treeloc.localise import survey_tree_yaw
    from treeloc.pipeline import map_survey
    from treeloc.simulate import Scenario, simulate

    path = (
        None
        if cache is None
        else Path(cache) / (_cache_key(scenario, orchard_seed, seed, small) + ".pkl")
    )
    if path is not None and path.exists():
        return cast(MappedSurvey, pickle.loads(path.read_bytes()))
    sim = simulate(Scenario(scenario), orchard_seed=orchard_seed, seed=seed, small=small)
    result = map_survey(sim.survey, TreelocConfig())
    rows = survey_rows(sim, result)
    t = result.trees
    gear_of = {p.row.row_id: int(p.row.gear) for p in result.passes}
    out = MappedSurvey(
        rows=rows,
        pass_id=np.asarray(t.row_id, dtype=np.int64),
        trunk_xy=np.column_stack([t.x, t.y]).astype(np.float64),
        heading={p.row.row_id: float(p.row.heading) for p in result.passes},
        gear=np.array([gear_of[int(r)] for r in t.row_id], dtype=np.int64),
        tree_yaw=survey_tree_yaw(result),
    )
    if say is not None:
        say(f"  {scenario} orchard {orchard_seed} seed {seed}: {len(rows)} passes, {len(t)} trees")
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        write_bytes(path, pickle.dumps(out))
    return out


@dataclass(frozen=True)
class SurveyScore:
    """Per-observation outcome of one variant on one query survey."""

    survey: str
    variant: str
    correct: np.ndarray  # (K,) bool
    scorable: np.ndarray  # (K,) bool
    after_turn: np.ndarray  # (K,) bool: among the first AFTER_TURN trees of a pass but the first
    start: np.ndarray  # (K,) int: position from the survey's start (0, 1, ...)


def _positions(pass_id: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(after_turn (K,) bool, start (K,) int) of a sequence of observations by pass."""
    k = pass_id.size
    new = np.concatenate([[True], pass_id[1:] != pass_id[:-1]])
    starts = np.flatnonzero(new)
    pos_in_pass = np.arange(k) - starts[np.cumsum(new) - 1]
    after = (pos_in_pass < AFTER_TURN) & (np.cumsum(new) > 1)
    return after, np.arange(k)


def score_turns(
    map_survey: MappedSurvey,
    queries: Sequence[tuple[str, MappedSurvey]],
    variants: Sequence[TurnVariant] = VARIANTS,
) -> list[SurveyScore]:
    """Localise each query against the map with each variant; per-observation outcomes."""
    from treeloc.config import DirectionModel, LocaliserConfig
    from treeloc.likelihood import default_match_likelihood
    from treeloc.localise import localise

    states = map_states(map_survey.rows)
    geometry = map_survey.geometry()
    lik = default_match_likelihood()
    out: list[SurveyScore] = []
    for label, q in queries:
        query = query_from_rows(map_survey.rows, q.rows)
        turns, advances = q.turns(), q.advances()
        after, start = _positions(q.pass_id)
        for v in variants:
            cfg = LocaliserConfig(direction=DirectionModel.MIRRORED, transitions=v.transitions)
            gear = q.gear if v.direction is Direction.KNOWN else None
            m = localise(
                v.mode,
                states.heights,
                states.row_starts,
                query.heights,
                lik,
                cfg,
                gear=gear,
                turns=turns,
                geometry=geometry,
                advances=advances,
            )
            out.append(
                SurveyScore(label, v.name, query.is_correct(m.tree), query.scorable, after, start)
            )
    return out


def _ratio(
    scores: Sequence[SurveyScore], select: Callable[[SurveyScore], np.ndarray]
) -> tuple[float, int]:
    hits = n = 0
    for s in scores:
        sel = select(s) & s.scorable
        hits += int(s.correct[sel].sum())
        n += int(sel.sum())
    return (hits / n if n else float("nan")), n


@dataclass
class TurnsResult:
    """Result of :func:`run_turns`: per-observation outcomes and the pooled ratios."""

    seeds: int
    small: bool
    scores: list[SurveyScore] = field(default_factory=list)

    @property
    def variant_names(self) -> list[str]:
        return list(dict.fromkeys(s.variant for s in self.scores))

    def table(self) -> dict[str, dict[str, tuple[float, int]]]:
        """variant -> measure -> (correct ratio, scorable trees)."""
        out: dict[str, dict[str, tuple[float, int]]] = {}
        for v in self.variant_names:
            sc = [s for s in self.scores if s.variant == v]
            out[v] = {
                "after_turn": _ratio(sc, lambda s: s.after_turn),
                "overall": _ratio(sc, lambda s: np.ones(s.correct.size, dtype=bool)),
                "after_start": _ratio(sc, lambda s: s.start >= AFTER_TURN),
                "start_1_5": _ratio(sc, lambda s: s.start < AFTER_TURN),
                "start_6_10": _ratio(
                    sc, lambda s: (s.start >= AFTER_TURN) & (s.start < 2 * AFTER_TURN)
                ),
                "kidnap_6_10": _ratio(
                    [s for s in sc if s.survey.startswith("kidnap")],
                    lambda s: (s.start >= AFTER_TURN) & (s.start < 2 * AFTER_TURN),
                ),
            }
        return out

    def format(self) -> str:
        tab = self.table()
        n_surveys = len({s.survey for s in self.scores})
        head = (
            f"{'variant':24s} {'first 5 after turn':>19s} {'whole survey':>15s} "
            f"{'trees 6-':>15s} {'start 1-5':>13s} {'start 6-10':>13s} {'kidnap 6-10':>13s}"
        )
        lines = [
            f"Turns: correct ratio (%) on {n_surveys} query surveys "
            f"({self.seeds} orchard(s){', small' if self.small else ''}), kidnapped starts, "
            "mirrored model; n = scorable trees",
            head,
            "-" * len(head),
        ]
        for v, m in tab.items():
            cells = [
                f"{_pct(m[k][0])} (n={m[k][1]})"
                for k in (
                    "after_turn",
                    "overall",
                    "after_start",
                    "start_1_5",
                    "start_6_10",
                    "kidnap_6_10",
                )
            ]
            lines.append(
                f"{v:24s} {cells[0]:>19s} {cells[1]:>15s} {cells[2]:>15s} {cells[3]:>13s} "
                f"{cells[4]:>13s} {cells[5]:>13s}"
            )
        for direction in (Direction.KNOWN, Direction.UNKNOWN):
            target = TurnVariant(Transitions.TURN, Mode.ONLINE, direction)
            on = tab.get(target.name)
            if on is None:
                continue
            d = "" if direction is Direction.KNOWN else " (gear unknown)"
            checks = [
                (f"{target.name}, first 5 after each turn >= 95%", on["after_turn"][0] >= 0.95),
                (f"{target.name}, whole surveys >= 98%", on["overall"][0] >= 0.98),
                (
                    f"{target.name}, whole surveys after the kidnapped start (trees 6-) >= 98%",
                    on["after_start"][0] >= 0.98,
                ),
                (f"{target.name}, kidnapped start trees 6-10 >= 90%", on["kidnap_6_10"][0] >= 0.90),
            ]
            lines += [f"target{d}: {name}: {'met' if ok else 'NOT met'}" for name, ok in checks]
        return "\n".join(lines)

    def write(self, out: Path) -> None:
        write_text(out / "turns.txt", self.format() + "\n")
        rows = ["survey,variant,obs,correct,scorable,after_turn"]
        for s in self.scores:
            for t in range(s.correct.size):
                rows.append(
                    f"{s.survey},{s.variant},{t},{int(s.correct[t])},{int(s.scorable[t])},{int(s.after_turn[t])}"
                )
        write_text(out / "turns.csv", "\n".join(rows) + "\n")


def _pct(x: float) -> str:
    return "   nan" if not np.isfinite(x) else f"{100 * x:6.2f}"


def run_turns(
    seeds: int, small: bool, cache: Path | None = None, say: Say | None = None
) -> TurnsResult:
    """The experiment (module docstring): ``seeds`` orchards, repeat and kidnapped surveys."""
    res = TurnsResult(seeds=int(seeds), small=bool(small))
    for k in range(int(seeds)):
        m = load_mapped("map", k, 0, small, cache, say)
        queries = [
            (f"{sc}{s}/o{k}", load_mapped(sc, k, s, small, cache, say))
            for sc, seeds_ in QUERY_SEEDS.items()
            for s in seeds_
        ]
        res.scores.extend(score_turns(m, [(lab, q) for lab, q in queries if q.rows]))
    return res
