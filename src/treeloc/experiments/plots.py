"""Figures (matplotlib, Agg): Fig. 4 (volume and difference of moving averages), Fig. 5
(a row's points coloured by segment, boundaries in red), and a segmented-row overview."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from treeloc.pipeline import PassResult
from treeloc.segment import State


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def truth_boundaries_m(p: PassResult, truth: NDArray[np.int64]) -> NDArray[np.float64]:
    """Along-row positions (m) where one truth tree's slices directly follow another's."""
    pos = np.flatnonzero((truth[1:] != truth[:-1]) & (truth[1:] >= 0) & (truth[:-1] >= 0)) + 1
    return np.asarray(p.features.s0_m + pos * p.features.slice_width_m, dtype=np.float64)


def fig4(p: PassResult, truth: NDArray[np.int64], path: Path) -> None:
    """Volume per slice and the broad-minus-narrow moving average along a row (paper Fig. 4)."""
    plt = _plt()
    f = p.features
    s = f.s0_m + (np.arange(f.volume.shape[0]) + 0.5) * f.slice_width_m
    fig, ax = plt.subplots(figsize=(12, 3.6))
    ax.plot(s, f.volume, color="tab:blue", lw=1, label="volume per slice")
    ax.plot(s, f.dma, color="tab:green", lw=1, label="difference of moving averages")
    for k, b in enumerate(truth_boundaries_m(p, truth)):
        ax.axvline(
            b,
            color="tab:red",
            lw=0.8,
            ls="--",
            label="truth boundary (touching crowns)" if k == 0 else None,
        )
    for k, b in enumerate(
        p.features.s0_m
        + p.segmentation.start[p.segmentation.state == State.BOUNDARY] * f.slice_width_m
    ):
        ax.axvline(b, color="black", lw=0.6, ls=":", label="detected boundary" if k == 0 else None)
    ax.axhline(0, color="grey", lw=0.5)
    ax.set_xlabel("Distance along row [m]")
    ax.set_ylabel("Volume [m$^3$]")
    ax.set_title(f"Fig. 4: volume and difference of moving averages, row pass {p.row.row_id}")
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def fig5(p: PassResult, path: Path, max_points: int = 200_000) -> None:
    """A row's points (along-row vs height) coloured by segment (paper Fig. 5): the same figure
    as ``treeloc plot points`` (:func:`treeloc.viz.points_figure`), whose palette keeps grey for
    gaps, red for boundaries and orange for small trees."""
    from treeloc.viz import points_figure, save

    save(points_figure(p, max_points), path)
