"""Localisation experiments: self-similarity (Fig. 11, Fig. 8) and robustness sweeps (Fig. 12).

Fig. 11: Eq. 2 differences between observations of the *same* tree in two surveys (same row
side) and between *different* trees; the match likelihood ``L(d) = P(D_same > d)`` (Fig. 8)
is one minus the empirical CDF of the former.

Fig. 12 (paper 4.4, Table 3): the ratio of correctly matched observations for the four
localiser variants - offline (forward-backward, smoothed best tree) / online (forward, filtered
best tree at each step) x directed / undirected - while one perturbation is swept:

* (a) real query rows with injected segmentation errors 0-0.25;
* (b) synthesised queries, segmentation error 0-0.25 (boundary 1 slice, height 0.25 m);
* (c) synthesised, height noise 0-1.0 m (boundary 1 slice, segmentation 0.05);
* (d) synthesised, boundary noise 0-3 slices (height 0.25 m, segmentation 0.05).

Directed: the direction of travel is known; when a query holds reverse-gear rows the
MIRRORED model is used with the known gear (forward rows move +1, reverse rows -1), otherwise
the paper's DIRECTED model. Undirected: the paper's UNDIRECTED model, no gear. Baselines on the
same queries: exhaustive sequence matching of a causal window (length 10 by default) and DTW on
chunks of 10 trees (:mod:`treeloc.experiments.sequences`), on the chunk's concatenated
signatures (DTW) or on its raw pass (DTW_RAW_PASS: blind to the query's segmentation, and on a
query synthesised from the map's own slices it sees the map's profile plus white noise, so it
is nearly immune to every perturbation but the height noise - an artefact of the synthesis).

Every query is drawn from ``SeedSequence([rng_seed, panel index, round(level * 1e6), repeat])``, so
each (panel, level, repeat) is reproducible and shared by all variants.
"""

from __future__ import annotations

import csv
from collections.abc import Callable, Sequence
from enum import StrEnum
from pathlib import Path
from typing import Any

import numpy as np

from treeloc.experiments.perturb import (
    MapStates,
    Query,
    RowObservation,
    inject_segmentation_errors,
    map_states,
    query_from_rows,
    synthesise_query,
)
from treeloc.experiments.sequences import (
    DtwProfile,
    dtw_per_observation,
    sequence_per_observation,
)
from treeloc.io.atomic import atomic_path
from treeloc.likelihood import (
    DifferenceScale,
    MatchLikelihood,
    default_match_likelihood,
    scale_differences,
)
from treeloc.localise import (
    DirectionModel,
    LocaliserConfig,
    Mode,
    localise,
)
from treeloc.signatures import signature_difference_many_vs_many

__all__ = [
    "DEFAULT_LEVELS",
    "DEFAULT_VARIANTS",
    "HMM_VARIANTS",
    "Panel",
    "Variant",
    "fig12",
    "fig12_sweep",
    "localise_variant",
    "panel_query_maker",
    "plot_fig12",
    "plot_self_similarity",
    "self_similarity",
    "write_table_csv",
]


class Variant(StrEnum):
    """Localisers compared in Fig. 12 (the four HMM variants) and the baselines."""

    OFFLINE_DIRECTED = "offline_directed"
    OFFLINE_UNDIRECTED = "offline_undirected"
    ONLINE_DIRECTED = "online_directed"
    ONLINE_UNDIRECTED = "online_undirected"
    SEQUENCE_MATCHING = "sequence_matching"
    DTW = "dtw"
    DTW_RAW_PASS = "dtw_raw_pass"

    @property
    def is_hmm(self) -> bool:
        """True for the four HMM variants."""
        return self in HMM_VARIANTS


HMM_VARIANTS = (
    Variant.OFFLINE_DIRECTED,
    Variant.OFFLINE_UNDIRECTED,
    Variant.ONLINE_DIRECTED,
    Variant.ONLINE_UNDIRECTED,
)

#: What :func:`fig12` runs by default: the HMM variants and two baselines (DTW on the
#: concatenated signatures; ``Variant.DTW_RAW_PASS`` aligns the raw pass instead).
DEFAULT_VARIANTS = (*HMM_VARIANTS, Variant.SEQUENCE_MATCHING, Variant.DTW)


class Panel(StrEnum):
    """The four panels of Fig. 12 (Table 3)."""

    REAL_SEGMENTATION = "a_real_segmentation"
    SYNTH_SEGMENTATION = "b_synthesised_segmentation"
    MEASUREMENT_NOISE = "c_measurement_noise"
    BOUNDARY_NOISE = "d_boundary_noise"


#: Swept levels per panel (Table 3 ranges, 6 levels each).
DEFAULT_LEVELS: dict[Panel, tuple[float, ...]] = {
    Panel.REAL_SEGMENTATION: (0.0, 0.05, 0.10, 0.15, 0.20, 0.25),
    Panel.SYNTH_SEGMENTATION: (0.0, 0.05, 0.10, 0.15, 0.20, 0.25),
    Panel.MEASUREMENT_NOISE: (0.0, 0.2, 0.4, 0.6, 0.8, 1.0),
    Panel.BOUNDARY_NOISE: (0.0, 0.6, 1.2, 1.8, 2.4, 3.0),
}

_LEVEL_LABEL = {
    Panel.REAL_SEGMENTATION: "segmentation error probability",
    Panel.SYNTH_SEGMENTATION: "segmentation error probability",
    Panel.MEASUREMENT_NOISE: "measurement noise std [m]",
    Panel.BOUNDARY_NOISE: "boundary noise std [slices]",
}


# --- Fig. 11: self-similarity -----------------------------------------------------------------


def self_similarity(
    map_rows: Sequence[RowObservation],
    query_rows: Sequence[RowObservation] | Query,
    scale: DifferenceScale = DifferenceScale.RAW,
    max_different: int | None = 200_000,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """Same-tree and different-tree height signature differences (Fig. 11, paper 4.1).

    Parameters
    ----------
    map_rows : sequence of RowObservation
        One survey (the map).
    query_rows : sequence of RowObservation, or Query
        Another survey of (some of) the same trees, with truth ids.
    scale : DifferenceScale
        RAW (default: the paper's Eq. 2, metres summed over slices; also the default scale of
        :class:`treeloc.likelihood.CalibrationConfig`) or PER_SLICE (divided by the longer
        signature's length). Pass the same scale to ``calibrate``.
    max_different : int, optional
        Seeded random subsample of the different-tree pairs.
    seed : int

    Returns
    -------
    same_diffs : (S,) float64
        d(observation, correct map state) for every observation and each of its correct
        states (same tree, same row side).
    different_diffs : (D,) float64
        d(observation, map state) for states of other trees. Pairs of the same truth tree
        seen from the other side of its line are in neither set.
    """
    states = map_states(map_rows)
    query = query_rows if isinstance(query_rows, Query) else query_from_rows(map_rows, query_rows)
    raw = signature_difference_many_vs_many(query.heights, states.heights)
    d = scale_differences(
        raw, query.heights.lengths[:, None], states.heights.lengths[None, :], scale
    )
    t_idx = np.repeat(np.arange(query.n_observations), np.diff(query.correct_offsets))
    same_mask = np.zeros(d.shape, dtype=bool)
    same_mask[t_idx, query.correct_values] = True
    # truth ids of the observations' correct trees, to drop the same tree from the other side
    obs_truth = np.full(query.n_observations, -2, dtype=np.int64)
    obs_truth[t_idx] = states.truth_ids[query.correct_values]
    other_side = (obs_truth[:, None] == states.truth_ids[None, :]) & (obs_truth[:, None] >= 0)
    different_mask = ~same_mask & ~other_side & query.scorable[:, None]
    same = d[same_mask]
    different = d[different_mask]
    if max_different is not None and different.size > max_different:
        rng = np.random.default_rng(seed)
        different = different[np.sort(rng.choice(different.size, max_different, replace=False))]
    return same, different


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_self_similarity(
    same_diffs: np.ndarray,
    different_diffs: np.ndarray,
    path: Path,
    likelihood: MatchLikelihood | None = None,
    scale: DifferenceScale = DifferenceScale.RAW,
) -> None:
    """Fig. 11 (densities of same / different tree differences) and Fig. 8 (L(d)) to a PNG.

    ``likelihood`` defaults to :func:`treeloc.likelihood.calibrate` of ``same_diffs``.
    """
    from treeloc.likelihood import CalibrationConfig, calibrate

    plt = _plt()
    lik = likelihood or calibrate(same_diffs, cfg=CalibrationConfig(scale=scale))
    hi = float(np.quantile(np.concatenate([same_diffs, different_diffs]), 0.995))
    bins = np.linspace(0.0, hi, 80)
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
    a.hist(
        same_diffs,
        bins=bins,
        density=True,
        alpha=0.6,
        color="tab:blue",
        label=f"same tree (n={same_diffs.size})",
    )
    a.hist(
        different_diffs,
        bins=bins,
        density=True,
        alpha=0.6,
        color="tab:red",
        label=f"different trees (n={different_diffs.size})",
    )
    unit = "m per slice" if DifferenceScale(scale) is DifferenceScale.PER_SLICE else "m x slices"
    a.set_xlabel(f"height signature difference [{unit}]")
    a.set_ylabel("density")
    a.set_title("Fig. 11: self-similarity distribution")
    a.legend()
    x = np.linspace(0.0, hi, 400)
    b.plot(x, lik(x), color="tab:blue")
    b.set_xlabel(f"height signature difference [{unit}]")
    b.set_ylabel("L(d) = P(D_same > d)")
    b.set_title("Fig. 8: match likelihood")
    b.set_ylim(0, 1.05)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# --- Fig. 12: robustness sweeps ---------------------------------------------------------------


def localise_variant(
    variant: Variant,
    states: MapStates,
    query: Query,
    likelihood: MatchLikelihood,
    cfg: LocaliserConfig | None = None,
    map_rows: Sequence[RowObservation] | None = None,
    window_length: int = 10,
) -> np.ndarray:
    """Best map state per observation with one localiser variant: (T,) int64.

    HMM variants use :mod:`treeloc.localise` (module docstring for directed / undirected);
    ``cfg`` supplies the motion parameters (its direction is overridden). The baselines need
    ``map_rows`` and use ``window_length``.
    """
    variant = Variant(variant)
    base = cfg or LocaliserConfig()
    if not variant.is_hmm:
        rows = map_rows if map_rows is not None else states.rows
        if variant is Variant.SEQUENCE_MATCHING:
            return sequence_per_observation(rows, query, window_length)
        profile = (
            DtwProfile.RAW_PASS
            if variant is Variant.DTW_RAW_PASS
            else DtwProfile.CONCATENATED_SIGNATURES
        )
        return dtw_per_observation(rows, query, window_length, profile=profile)
    directed = variant in (Variant.OFFLINE_DIRECTED, Variant.ONLINE_DIRECTED)
    gear = None
    if directed and np.any(query.gear < 0):
        direction = DirectionModel.MIRRORED
        gear = query.gear.astype(np.int64)
    else:
        direction = DirectionModel.DIRECTED if directed else DirectionModel.UNDIRECTED
    lcfg = base.model_copy(update={"direction": direction})
    mode = Mode.OFFLINE if variant.value.startswith("offline") else Mode.ONLINE
    return localise(
        mode, states.heights, states.row_starts, query.heights, likelihood, lcfg, gear=gear
    ).tree


def fig12_sweep(
    map_rows: Sequence[RowObservation],
    make_query: Callable[[float, np.random.Generator], Query],
    levels: Sequence[float],
    variants: Sequence[Variant] = HMM_VARIANTS,
    repeats: int = 3,
    rng_seed: int = 0,
    panel: Panel | str = Panel.SYNTH_SEGMENTATION,
    likelihood: MatchLikelihood | None = None,
    cfg: LocaliserConfig | None = None,
    window_length: int = 10,
    dtw_repeats: int | None = 1,
) -> list[dict]:
    """Correct-match ratio per level, repeat and variant for one Fig. 12 panel.

    Parameters
    ----------
    map_rows : sequence of RowObservation
        The map.
    make_query : callable (level, rng) -> Query
        Builds one perturbed query (e.g. :func:`panel_query_maker`).
    levels : sequence of float
        Swept parameter values.
    variants : sequence of Variant
    repeats : int
        Independent queries per level.
    rng_seed : int
    panel : Panel or str
        Label (and part of the seed).
    likelihood : MatchLikelihood, optional
        Default :func:`treeloc.likelihood.default_match_likelihood` (paper noise model).
    cfg : LocaliserConfig, optional
        Motion parameters for the HMM variants.
    window_length : int
        Baselines' sequence length.
    dtw_repeats : int, optional
        Run the DTW baseline on the first ``dtw_repeats`` repeats of each level only (it is
        ~3 s per query on a 600-tree map, the HMM variants ~1 s together); None = all.

    Returns
    -------
    list of dict
        One row per (level, repeat, variant): ``panel, level, variant, repeat, ratio,
        n_observations, n_scorable, seed``.
    """
    states = map_states(map_rows)
    lik = likelihood or default_match_likelihood()
    panel_label = panel.value if isinstance(panel, Panel) else str(panel)
    panel_idx = list(Panel).index(Panel(panel)) if panel_label in set(Panel) else 99
    out = []
    for level in levels:
        for rep in range(repeats):
            out += _sweep_point(
                states,
                map_rows,
                make_query,
                float(level),
                rep,
                variants,
                int(rng_seed),
                panel_idx,
                panel_label,
                lik,
                cfg,
                window_length,
                dtw_repeats,
            )
    return out


def _sweep_point(
    states: MapStates,
    map_rows: Sequence[RowObservation],
    make_query: Callable[[float, np.random.Generator], Query],
    level: float,
    rep: int,
    variants: Sequence[Variant],
    rng_seed: int,
    panel_idx: int,
    panel_label: str,
    lik: MatchLikelihood,
    cfg: LocaliserConfig | None,
    window_length: int,
    dtw_repeats: int | None,
) -> list[dict]:
    level_key = round(level * 1_000_000)  # the level's value, not its position in the list
    seed_seq = np.random.SeedSequence([rng_seed, panel_idx, level_key, rep])
    query = make_query(level, np.random.default_rng(seed_seq))
    out = []
    for v in variants:
        if (
            Variant(v) in (Variant.DTW, Variant.DTW_RAW_PASS)
            and dtw_repeats is not None
            and rep >= dtw_repeats
        ):
            continue
        best = localise_variant(Variant(v), states, query, lik, cfg, map_rows, window_length)
        out.append(
            {
                "panel": panel_label,
                "level": float(level),
                "variant": Variant(v).value,
                "repeat": rep,
                "ratio": query.correct_ratio(best),
                "n_observations": query.n_observations,
                "n_scorable": int(query.scorable.sum()),
                "seed": f"{int(rng_seed)}/{panel_idx}/{level_key}/{rep}",
            }
        )
    return out


def panel_query_maker(
    panel: Panel,
    map_rows: Sequence[RowObservation],
    real_query_rows: Sequence[RowObservation] | None = None,
    height_std_m: float = 0.25,
    boundary_std_slices: float = 1.0,
    seg_error_prob: float = 0.05,
) -> Callable[[float, np.random.Generator], Query]:
    """The query builder of one Fig. 12 panel (Table 3); the fixed parameters default to the
    paper's real levels."""
    panel = Panel(panel)
    if panel is Panel.REAL_SEGMENTATION:
        if real_query_rows is None:
            raise ValueError("panel (a) needs real query rows")
        rows = list(real_query_rows)

        def real(level: float, rng: np.random.Generator) -> Query:
            return query_from_rows(map_rows, inject_segmentation_errors(rows, rng, level))

        return real

    def synth(level: float, rng: np.random.Generator) -> Query:
        h, b, s = height_std_m, boundary_std_slices, seg_error_prob
        if panel is Panel.SYNTH_SEGMENTATION:
            s = level
        elif panel is Panel.MEASUREMENT_NOISE:
            h = level
        else:
            b = level
        return synthesise_query(
            map_rows, rng, height_std_m=h, boundary_std_slices=b, seg_error_prob=s
        )

    return synth


def fig12(
    map_rows: Sequence[RowObservation],
    real_query_rows: Sequence[RowObservation] | None = None,
    panels: Sequence[Panel] = tuple(Panel),
    levels: dict[Panel, Sequence[float]] | None = None,
    variants: Sequence[Variant] = DEFAULT_VARIANTS,
    repeats: int = 3,
    rng_seed: int = 0,
    likelihood: MatchLikelihood | None = None,
    cfg: LocaliserConfig | None = None,
    dtw_repeats: int | None = 1,
) -> list[dict]:
    """All panels of Fig. 12 (panel (a) skipped when no real query rows are given); the
    parameters are those of :func:`fig12_sweep`, ``levels`` per panel (default
    :data:`DEFAULT_LEVELS`)."""
    lik = likelihood or default_match_likelihood()
    table: list[dict] = []
    for p in panels:
        p = Panel(p)
        if p is Panel.REAL_SEGMENTATION and real_query_rows is None:
            continue
        lv = (levels or {}).get(p, DEFAULT_LEVELS[p])
        maker = panel_query_maker(p, map_rows, real_query_rows)
        table += fig12_sweep(
            map_rows, maker, lv, variants, repeats, rng_seed, p, lik, cfg, dtw_repeats=dtw_repeats
        )
    return table


_STYLE = {
    Variant.OFFLINE_DIRECTED: ("tab:blue", "-"),
    Variant.OFFLINE_UNDIRECTED: ("tab:blue", "--"),
    Variant.ONLINE_DIRECTED: ("tab:red", "-"),
    Variant.ONLINE_UNDIRECTED: ("tab:red", "--"),
    Variant.SEQUENCE_MATCHING: ("tab:green", ":"),
    Variant.DTW: ("tab:grey", ":"),
    Variant.DTW_RAW_PASS: ("tab:brown", ":"),
}


def plot_fig12(table: Sequence[dict], path: Path) -> None:
    """Fig. 12: one panel per swept parameter; mean over repeats with a min-max band."""
    plt = _plt()
    panels = [p for p in Panel if any(r["panel"] == p.value for r in table)]
    fig, axes = plt.subplots(
        1, max(len(panels), 1), figsize=(4.2 * max(len(panels), 1), 3.8), squeeze=False
    )
    for ax, p in zip(axes[0], panels, strict=False):
        rows = [r for r in table if r["panel"] == p.value]
        for v in Variant:
            vr = [r for r in rows if r["variant"] == v.value]
            if not vr:
                continue
            levels = sorted({r["level"] for r in vr})
            vals = [np.array([r["ratio"] for r in vr if r["level"] == lv]) for lv in levels]
            mean = np.array([np.nanmean(x) for x in vals])
            color, ls = _STYLE[v]
            ax.plot(levels, mean, color=color, ls=ls, label=v.value.replace("_", " "))
            ax.fill_between(
                levels,
                [np.nanmin(x) for x in vals],
                [np.nanmax(x) for x in vals],
                color=color,
                alpha=0.12,
                lw=0,
            )
        ax.set_xlabel(_LEVEL_LABEL[p])
        ax.set_ylabel("ratio of correctly matched trees")
        ax.set_title(f"Fig. 12({p.value[0]})")
        ax.set_ylim(0, 1.02)
    # one legend below the panels, clear of every curve
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(
        handles, labels, fontsize=8, loc="lower center", ncol=min(len(labels), 6), frameon=False
    )
    fig.tight_layout(rect=(0, 0.1, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_table_csv(table: Sequence[dict], path: Path) -> None:
    """Every number of a sweep table as CSV (columns: the dict keys of the first row)."""
    if not table:
        raise ValueError("empty table")
    path = Path(path)
    with atomic_path(path, overwrite=True) as tmp, tmp.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(table[0]))
        w.writeheader()
        w.writerows(table)
