"""Table 1 (paper 4.2): segmentation on simulated ``map`` (d1-like) and ``dense`` surveys.

Runs the mapping pipeline's stages once per survey, then segments the same slices with each
model: the 4-state HSMM with hand-set likelihoods (paper), the same with likelihoods fitted on
labelled passes of *other* orchards (ours), and the 3-state height-only baseline of Wellington
et al. Counts against truth with :mod:`treeloc.experiments.segmentation_eval`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from treeloc.config import TreelocConfig
from treeloc.experiments.segmentation_eval import SegmentationCounts, evaluate_pass, slice_truth
from treeloc.experiments.truth import contiguous_labels, truth_states
from treeloc.pipeline import PassResult, map_survey
from treeloc.segment import Model, SegmentationConfig, fit_likelihoods, segment_row

PAPER_TABLE1 = {
    "true_positives": 579,
    "false_positives": 0,
    "false_negatives": 0,
    "boundary_errors": 2,
}

#: orchard seeds used only to fit the likelihoods; evaluation seeds start at 0
FIT_SEED_BASE = 1000


@dataclass
class SurveyPasses:
    """The passes of one simulated survey with their truth per slice."""

    label: str
    passes: list[PassResult]
    truth: list[np.ndarray]  # per pass: (T,) majority truth tree id per slice
    small_ids: set[int]
    n_truth_passes: int
    n_found_passes: int


@dataclass
class Table1Result:
    counts: dict[str, SegmentationCounts] = field(default_factory=dict)  # key: "scenario/model"
    passes_found: dict[str, tuple[int, int]] = field(
        default_factory=dict
    )  # scenario -> (found, truth)
    fitted: SegmentationConfig | None = None


def simulated_passes(
    scenario: str, orchard_seed: int, seed: int, small: bool, cfg: TreelocConfig
) -> SurveyPasses:
    """Simulate a survey, run the mapping stages, and attach truth per slice."""
    from treeloc.simulate import Scenario, simulate

    sim = simulate(Scenario(scenario), orchard_seed=orchard_seed, seed=seed, small=small)
    result = map_survey(sim.survey, cfg)
    labels = np.asarray(sim.truth.point_tree_id)
    # Truth per slice: the majority label of its points, each tree made one run (overlapping
    # crowns are cut at the middle of their overlap).
    truth = [
        contiguous_labels(
            slice_truth(p.point_slice, labels[p.point_index], p.features.height.shape[0])
        )
        for p in result.passes
    ]
    kinds = np.asarray(sim.truth.trees["kind"])
    small_ids = set(np.asarray(sim.truth.trees["tree_id"])[kinds == "small"].tolist())
    passes_t = sim.truth.passes
    t0, t1 = np.asarray(passes_t["t_start"], float), np.asarray(passes_t["t_end"], float)
    found = 0
    for a, b in zip(t0, t1, strict=True):
        over = [min(b, p.row.t_end) - max(a, p.row.t_start) for p in result.passes]
        found += int(bool(over) and max(over) > 0.5 * (b - a))
    return SurveyPasses(
        f"{scenario} orchard {orchard_seed}", result.passes, truth, small_ids, len(t0), found
    )


def fit_on(surveys: list[SurveyPasses], base: SegmentationConfig) -> SegmentationConfig:
    """Fit the observation likelihoods on labelled passes (truth states per slice)."""
    feats = [p.features for s in surveys for p in s.passes]
    states = [truth_states(t, s.small_ids) for s in surveys for t in s.truth]
    return fit_likelihoods(feats, states, base)


def evaluate(surveys: list[SurveyPasses], seg_cfg: SegmentationConfig) -> SegmentationCounts:
    total = SegmentationCounts()
    for s in surveys:
        for p, truth in zip(s.passes, s.truth, strict=True):
            seg = segment_row(p.features, seg_cfg, p.trunks_m)
            starts, stops, _small = seg.trees()
            total += evaluate_pass(truth, starts, stops)
    return total


def run_table1(
    seeds: int = 3, small: bool = False, cfg: TreelocConfig | None = None
) -> Table1Result:
    """Table 1 over ``seeds`` orchards of ``map`` and ``dense``; fitting on other orchards."""
    cfg = cfg or TreelocConfig()
    hand = cfg.segmentation
    fit_surveys = [simulated_passes("map", FIT_SEED_BASE + k, 0, small, cfg) for k in range(2)]
    fitted = fit_on(fit_surveys, hand)
    models = {
        "4-state hand-set": hand,
        "4-state fitted": fitted,
        "3-state Wellington": hand.model_copy(update={"model": Model.WELLINGTON3}),
    }
    out = Table1Result(fitted=fitted)
    for scenario in ("map", "dense"):
        surveys = [simulated_passes(scenario, k, 0, small, cfg) for k in range(seeds)]
        out.passes_found[scenario] = (
            sum(s.n_found_passes for s in surveys),
            sum(s.n_truth_passes for s in surveys),
        )
        for name, seg_cfg in models.items():
            out.counts[f"{scenario}/{name}"] = evaluate(surveys, seg_cfg)
    return out


def format_table1(res: Table1Result) -> str:
    head = f"{'survey / model':34s} " + " ".join(
        f"{name:>{width}s}"
        for name, width in (("trees", 6), ("TP", 6), ("FP", 4), ("FN", 4), ("merge", 5))
        + (("split", 5), ("bnd.err", 7), ("recall%", 8), ("FP%", 5), ("m+s%", 5))
    )
    lines = [head, "-" * len(head)]
    lines.append(
        f"{'paper d1 (579 trees, by eye)':34s} {579:6d} {579:6d} {0:4d} {0:4d} {'-':>5s} {'-':>5s} "
        f"{2:7d} {100.0:8.2f} {0.0:5.2f} {'-':>5s}"
    )
    for key, c in res.counts.items():
        lines.append(
            f"{key:34s} {c.truth_trees:6d} {c.true_positives:6d} {c.false_positives:4d} "
            f"{c.false_negatives:4d} {c.merges:5d} {c.splits:5d} {c.boundary_errors:7d} "
            f"{100 * c.recall:8.2f} {100 * c.false_positive_rate:5.2f} "
            f"{100 * c.merge_split_rate:5.2f}"
        )
    for scen, (found, total) in res.passes_found.items():
        lines.append(f"row sides found ({scen}): {found} of {total}")
    return "\n".join(lines)


__all__ = ["PAPER_TABLE1", "format_table1", "run_table1"]
