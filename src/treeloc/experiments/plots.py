"""Figures (matplotlib, Agg): Fig. 4 (volume and difference of moving averages), Fig. 5
(a row's points coloured by segment, boundaries in red), and a segmented-row overview."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from treeloc.pipeline import PassResult
from treeloc.segment import State


def _plt():  # type: ignore[no-untyped-def]
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def truth_boundaries_m(p: PassResult, truth: NDArray[np.int64]) -> NDArray[np.float64]:
    """Along-row positions (m) where one truth tree's slices directly follow another's."""
    pos = np.flatnonzero((truth[1:] != truth[:-1]) & (truth[1:] >= 0) & (truth[:-1] >= 0)) + 1
    return p.features.s0_m + pos * p.features.slice_width_m


def fig4(p: PassResult, truth: NDArray[np.int64], path: Path) -> None:
    """Volume per slice and the broad-minus-narrow moving average along a row (paper Fig. 4)."""
    plt = _plt()
    f = p.features
    s = f.s0_m + (np.arange(f.volume.shape[0]) + 0.5) * f.slice_width_m
    fig, ax = plt.subplots(figsize=(12, 3.6))
    ax.plot(s, f.volume, color="tab:blue", lw=1, label="volume per slice")
    ax.plot(s, f.dma, color="tab:green", lw=1, label="difference of moving averages")
    for k, b in enumerate(truth_boundaries_m(p, truth)):
        ax.axvline(b, color="tab:red", lw=0.8, ls="--", label="truth boundary (touching crowns)" if k == 0 else None)
    for k, b in enumerate(p.features.s0_m + p.segmentation.start[p.segmentation.state == State.BOUNDARY] * f.slice_width_m):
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
    """A row's points (along-row vs height) coloured by segment; boundaries in red (Fig. 5)."""
    plt = _plt()
    f = p.features
    seg = p.segmentation
    ok = p.point_slice >= 0
    s, h, sl = p.point_s[ok], p.point_height[ok], p.point_slice[ok]
    if s.size > max_points:
        pick = np.random.default_rng(0).choice(s.size, max_points, replace=False)
        s, h, sl = s[pick], h[pick], sl[pick]
    seg_of_slice = np.repeat(np.arange(seg.start.shape[0]), seg.end - seg.start)
    state_of_point = seg.states[sl]
    seg_of_point = seg_of_slice[sl]
    fig, ax = plt.subplots(figsize=(14, 3.8))
    gap = (state_of_point == State.GAP)
    ax.scatter(s[gap], h[gap], s=0.3, c="lightgrey", rasterized=True)
    colours = plt.get_cmap("tab20")(np.arange(20))
    tree = (state_of_point == State.TREE) | (state_of_point == State.SMALL)
    ax.scatter(s[tree], h[tree], s=0.3, c=colours[seg_of_point[tree] % 20], rasterized=True)
    bnd = state_of_point == State.BOUNDARY
    ax.scatter(s[bnd], h[bnd], s=0.6, c="red", rasterized=True)
    ax.set_xlabel("Distance along row [m]")
    ax.set_ylabel("Height above ground [m]")
    ax.set_title(f"Fig. 5: segmentation of row pass {p.row.row_id}: a colour per tree, boundaries red, gaps grey")
    ax.set_xlim(f.s0_m, f.s0_m + f.height.shape[0] * f.slice_width_m)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
