"""Fig. 11 self-similarity and Fig. 12 sweeps: smoke tests and sanity of the variant ordering."""

from __future__ import annotations

import csv

import numpy as np
import pytest

from treeloc.experiments.localisation import (
    DEFAULT_VARIANTS,
    HMM_VARIANTS,
    Panel,
    Variant,
    fig12,
    fig12_sweep,
    localise_variant,
    panel_query_maker,
    plot_fig12,
    plot_self_similarity,
    self_similarity,
    write_table_csv,
)
from treeloc.experiments.perturb import (
    RowObservation,
    map_states,
    synthesise_query,
    synthetic_orchard_rows,
)
from treeloc.likelihood import DifferenceScale, default_match_likelihood
from treeloc.signatures import signature_difference

SEED = 4242


@pytest.fixture(scope="module")
def rows():
    return synthetic_orchard_rows(np.random.default_rng(SEED), n_rows=4, trees_per_row=(20, 30))


@pytest.fixture(scope="module")
def lik():
    return default_match_likelihood()


def _repeat_survey(rows, rng):
    """Re-scanned rows with truth ids: noisy heights and boundaries, no segmentation errors."""
    q = synthesise_query(rows, rng, 0.25, 1.0, 0.0)
    return [
        RowObservation(
            r.heights,
            r.volumes,
            r.starts,
            r.stops,
            map_states(rows).truth_ids[r.truth_ids],
            r.row_key,
            r.gear,
        )
        for r in q.rows
    ]


def test_self_similarity_oracle(rows, tmp_path):
    real = _repeat_survey(rows, np.random.default_rng(1))
    same, diff = self_similarity(rows, real, max_different=None, scale=DifferenceScale.PER_SLICE)
    st = map_states(rows)
    n = st.n_states
    assert same.size == n and diff.size == n * (n - 1)
    # oracle for a few pairs (PER_SLICE: divided by the longer length)
    obs = real[0].height_signatures()
    for k in (0, 3):
        a, b = np.asarray(obs[k]), np.asarray(st.heights[k])
        assert same[k] == pytest.approx(signature_difference(a, b) / max(a.size, b.size))
    assert np.median(same) < 0.5 * np.median(diff)
    plot_self_similarity(same, diff, tmp_path / "fig11.png", scale=DifferenceScale.PER_SLICE)
    raw, _ = self_similarity(rows, real, max_different=10)
    a, b = np.asarray(obs[1]), np.asarray(st.heights[1])
    assert raw[1] == pytest.approx(signature_difference(a, b))
    assert (tmp_path / "fig11.png").stat().st_size > 10_000


def test_self_similarity_excludes_other_side(rows):
    other = RowObservation(
        rows[1].heights,
        rows[1].volumes,
        rows[1].starts[: rows[0].n_trees],
        rows[1].stops[: rows[0].n_trees],
        rows[0].truth_ids[: rows[1].n_trees],
        row_key="B",
    )
    map_rows = [rows[0], other]
    same, diff = self_similarity(map_rows, [rows[0]], max_different=None)
    k = min(rows[0].n_trees, rows[1].n_trees)
    n_map = rows[0].n_trees + other.n_trees
    assert same.size == rows[0].n_trees
    assert np.all(same == 0.0)
    # each observation: all map states but its own and its other-side twin (if any)
    expected = rows[0].n_trees * n_map - rows[0].n_trees - min(k, other.n_trees)
    assert diff.size == expected


def test_variants_perfect_on_clean_query(rows, lik):
    st = map_states(rows)
    q = synthesise_query(rows, np.random.default_rng(2), 0.0, 0.0, 0.0)
    for v in Variant:
        best = localise_variant(v, st, q, lik, map_rows=rows, window_length=5)
        assert q.correct_ratio(best) > 0.97, v


def test_reverse_gear_directed_uses_mirrored(rows, lik):
    st = map_states(rows)
    q = synthesise_query(rows, np.random.default_rng(3), 0.1, 0.5, 0.0, reverse_prob=0.5)
    assert (q.gear < 0).any()
    best = localise_variant(Variant.OFFLINE_DIRECTED, st, q, lik)
    assert q.correct_ratio(best) > 0.95


def test_fig12_smoke_and_ordering(rows, lik, tmp_path):
    maker = panel_query_maker(Panel.SYNTH_SEGMENTATION, rows)
    table = fig12_sweep(
        rows,
        maker,
        levels=(0.0, 0.25),
        variants=HMM_VARIANTS,
        repeats=3,
        rng_seed=SEED,
        panel=Panel.SYNTH_SEGMENTATION,
        likelihood=lik,
    )
    assert len(table) == 2 * 3 * 4
    assert all(0.0 <= r["ratio"] <= 1.0 for r in table)

    def mean(v, level=None):
        return np.mean(
            [
                r["ratio"]
                for r in table
                if r["variant"] == v.value and (level is None or r["level"] == level)
            ]
        )

    assert mean(Variant.OFFLINE_DIRECTED) >= mean(Variant.ONLINE_UNDIRECTED)
    assert mean(Variant.OFFLINE_DIRECTED, 0.0) > 0.9
    # reproducible: same seed, same numbers
    again = fig12_sweep(
        rows,
        maker,
        levels=(0.25,),
        variants=(Variant.ONLINE_DIRECTED,),
        repeats=1,
        rng_seed=SEED,
        panel=Panel.SYNTH_SEGMENTATION,
        likelihood=lik,
    )
    first = [
        r
        for r in table
        if r["level"] == 0.25 and r["repeat"] == 0 and r["variant"] == Variant.ONLINE_DIRECTED.value
    ]
    assert again[0]["ratio"] == first[0]["ratio"]
    write_table_csv(table, tmp_path / "fig12.csv")
    with (tmp_path / "fig12.csv").open() as fh:
        back = list(csv.DictReader(fh))
    assert len(back) == len(table) and float(back[5]["ratio"]) == pytest.approx(table[5]["ratio"])
    plot_fig12(table, tmp_path / "fig12.png")
    assert (tmp_path / "fig12.png").stat().st_size > 10_000


def test_fig12_all_panels_tiny(lik, tmp_path):
    rows = synthetic_orchard_rows(np.random.default_rng(SEED + 1), n_rows=2, trees_per_row=(12, 15))
    real = _repeat_survey(rows, np.random.default_rng(9))
    levels = {p: (0.0, 0.2) for p in Panel}
    table = fig12(rows, real, levels=levels, repeats=1, rng_seed=1, likelihood=lik)
    panels = {r["panel"] for r in table}
    assert panels == {p.value for p in Panel}
    assert {r["variant"] for r in table} == {v.value for v in DEFAULT_VARIANTS}
    plot_fig12(table, tmp_path / "all.png")


def test_reverse_experiment_includes_the_stop_reverse_survey():
    """`experiment reverse` scores the reverse and the stop-reverse survey of each orchard; the
    stop-reverse one (forward, stop, back in reverse gear along the same side) is localised
    with the mirrored model (on these tiny rows without the gear only partly: 68%; full-size
    orchards 100%, README)."""
    from treeloc.experiments.localisation_runs import run_reverse

    res = run_reverse(1, small=True)
    assert res.name == "reverse"  # written to reverse.txt (the variants' loop once renamed it)
    assert [r.split()[2] for r in res.per_rows] == ["reverse", "stoprev"]
    (_, n_reverse), (ratio, n_stoprev) = res.results["offline mirrored+gear"]
    assert n_stoprev > n_reverse  # three passes along the side against one
    assert ratio >= 0.9
    assert res.results["offline mirrored"][1][0] > res.results["offline undirected"][1][0]
