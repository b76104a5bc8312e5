"""survey_rows on a real (small) simulated survey, and one experiment end to end."""

from __future__ import annotations

from difflib import SequenceMatcher

import numpy as np
import pytest

from treeloc.experiments import EXPERIMENTS, ExperimentName
from treeloc.experiments.localisation_runs import survey_rows


@pytest.fixture(scope="module")
def repeat_rows():
    from treeloc.pipeline import map_survey
    from treeloc.simulate import Scenario, simulate

    sim = simulate(Scenario.REPEAT, orchard_seed=0, seed=1, small=True, rate_hz=15)
    return sim, survey_rows(sim, map_survey(sim.survey))


def test_survey_rows_truth_follows_observation_order(repeat_rows):
    sim, rows = repeat_rows
    passes = sim.truth.passes
    obs = sim.truth.observations
    assert len(rows) == len(passes["pass_id"])  # both sides of the line found
    matched = total = 0
    for r, pid, line, side in zip(
        rows, passes["pass_id"], passes["line"], passes["side"], strict=True
    ):
        assert r.row_key == int(line) * 2 + (side == "right")
        assert r.gear == 1
        sel = (obs["pass_id"] == pid) & (obs["kind"] != "missing")
        expected = obs["tree_id"][sel][np.argsort(obs["order"][sel])].tolist()
        got = r.truth_ids.tolist()
        blocks = SequenceMatcher(a=got, b=expected, autojunk=False).get_matching_blocks()
        matched += sum(b.size for b in blocks)
        total += len(got)
        # every detected tree of the row side is a tree of that line
        assert set(got) <= set(obs["tree_id"][obs["pass_id"] == pid].tolist()) | {-1}
    assert total >= 15
    assert matched >= 0.8 * total  # in order, most trees


def test_survey_rows_slices_match_pipeline(repeat_rows):
    _sim, rows = repeat_rows
    for r in rows:
        assert r.heights.size == r.volumes.size
        assert np.all(r.stops > r.starts) and np.all(r.starts[1:] >= r.stops[:-1])
        assert r.heights[r.starts[0] : r.stops[0]].max() > 1.0  # a tree, not ground


def test_fig11_experiment_writes_its_files(tmp_path):
    lines: list[str] = []
    EXPERIMENTS[ExperimentName.FIG11](tmp_path, 1, True, lines.append)
    for name in ("fig11.png", "fig11.txt", "fig11_differences.npz"):
        assert (tmp_path / name).stat().st_size > 0
    text = "\n".join(lines)
    assert "same tree" in text and "different tree" in text
    d = np.load(tmp_path / "fig11_differences.npz")
    assert d["same"].size > 10 and np.median(d["same"]) < np.median(d["different"])


def test_table2_runs_on_individual_trees(tmp_path):
    """``--trees individual``: the surveys are simulated with individual trees (their map
    differs from the simple trees'), and the table says so."""
    from treeloc.experiments.localisation_runs import load_rows

    lines: list[str] = []
    EXPERIMENTS[ExperimentName.TABLE2](tmp_path, 1, True, lines.append, "individual")
    assert "individual trees" in (tmp_path / "table2.txt").read_text()
    simple = load_rows("map", 0, 0, True)
    individual = load_rows("map", 0, 0, True, trees="individual")
    assert not np.array_equal(simple[0].heights, individual[0].heights)
