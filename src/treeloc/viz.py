"""Figures of a user's own data (matplotlib, Agg): a row's profile and segmentation (as Fig. 4),
a row's points by segment (as Fig. 5), matches along a query, a plan view of the map.

Everything here works from a map (and optionally its survey or a MATCHES.csv): the map stores
each pass's slice profiles and each tree's slice range, so a row's segmentation is redrawn
without the survey. Colours: gaps grey, boundaries red, small trees orange; trees cycle through
a palette that holds neither grey nor red.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from treeloc.errors import InputError
from treeloc.treemap import TreeMap

__all__ = ["TREE_COLOURS", "matches_figure", "plan_figure", "points_figure", "row_figure", "save"]

GAP_COLOUR = "#b0b0b0"
BOUNDARY_COLOUR = "#d62728"
SMALL_COLOUR = "#ff7f0e"
#: per-tree colours: tab10 without its grey, red and orange (reserved above)
TREE_COLOURS = ("#1f77b4", "#2ca02c", "#9467bd", "#8c564b", "#e377c2", "#bcbd22", "#17becf")


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save(fig: Any, path: str | Path) -> None:
    """Write a figure atomically (PNG or SVG by the name's suffix) and close it."""
    from treeloc.io.atomic import atomic_path

    path = Path(path)
    with atomic_path(path, overwrite=True) as tmp:
        fig.savefig(tmp, dpi=110, format=path.suffix.lstrip(".") or "png")
    _plt().close(fig)


def _row_index(tree_map: TreeMap, row_id: int) -> int:
    rows = tree_map.rows.row_id
    hit = np.flatnonzero(rows == row_id)
    if hit.size == 0:
        raise InputError(
            "--row", f"the map has no row pass {row_id} (rows: {', '.join(map(str, rows))})"
        )
    return int(hit[0])


def row_segments(
    tree_map: TreeMap, row_id: int
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.bool_]]:
    """(starts, stops, small) slice ranges of the trees of one row pass, in scanning order."""
    t = tree_map.trees
    sel = np.flatnonzero(t.row_id == row_id)
    order = sel[np.argsort(t.slice_start[sel], kind="stable")]
    return t.slice_start[order], t.slice_stop[order], t.small[order]


def row_figure(tree_map: TreeMap, row_id: int) -> Any:
    """A row pass's slice height and volume with its segmentation (trees, small trees, gaps,
    boundaries where two trees touch), as the paper's Fig. 4."""
    plt = _plt()
    _row_index(tree_map, row_id)
    sl = tree_map.rows.slices.get(int(row_id))
    if sl is None:
        raise InputError("--row", f"the map holds no slice profile for row pass {row_id}")
    s = sl.s0_m + (np.arange(sl.height.size) + 0.5) * sl.slice_width_m
    starts, stops, small = row_segments(tree_map, row_id)
    fig, (ax_h, ax_v) = plt.subplots(2, 1, figsize=(13, 5.2), sharex=True)
    for ax, y, label in ((ax_h, sl.height, "height [m]"), (ax_v, sl.volume, "volume [m$^3$]")):
        ax.plot(s, y, color="black", lw=0.8)
        ax.set_ylabel(label)
        x0 = sl.s0_m
        prev_stop = None
        for k, (a, b, sm) in enumerate(zip(starts, stops, small, strict=True)):
            lo, hi = x0 + a * sl.slice_width_m, x0 + b * sl.slice_width_m
            colour = SMALL_COLOUR if sm else TREE_COLOURS[k % len(TREE_COLOURS)]
            ax.axvspan(lo, hi, color=colour, alpha=0.25, lw=0)
            if prev_stop is not None and a - prev_stop <= 1:
                ax.axvline(lo, color=BOUNDARY_COLOUR, lw=1.0)
            prev_stop = b
    ax_h.set_title(
        f"Row pass {row_id}: {len(starts)} trees ({int(small.sum())} small); "
        "shaded: trees, orange: small trees, red: boundaries, white: gaps"
    )
    ax_v.set_xlabel("distance along the pass [m]")
    fig.tight_layout()
    return fig


def points_figure(pass_result: Any, max_points: int = 200_000) -> Any:
    """A row pass's points (along-row vs height) coloured by segment, as the paper's Fig. 5.

    ``pass_result``: a :class:`treeloc.pipeline.PassResult` (from mapping the survey).
    """
    from treeloc.segment import State

    plt = _plt()
    p = pass_result
    f, seg = p.features, p.segmentation
    ok = p.point_slice >= 0
    s, h, sl = p.point_s[ok], p.point_height[ok], p.point_slice[ok]
    if s.size > max_points:
        pick = np.random.default_rng(0).choice(s.size, max_points, replace=False)
        s, h, sl = s[pick], h[pick], sl[pick]
    seg_of_slice = np.repeat(np.arange(seg.start.shape[0]), seg.end - seg.start)
    state = seg.states[sl]
    seg_id = seg_of_slice[sl]
    fig, ax = plt.subplots(figsize=(14, 3.8))
    gap = state == State.GAP
    ax.scatter(s[gap], h[gap], s=0.3, c=GAP_COLOUR, rasterized=True)
    palette = np.array(TREE_COLOURS)
    tree = state == State.TREE
    ax.scatter(s[tree], h[tree], s=0.3, c=palette[seg_id[tree] % palette.size], rasterized=True)
    small = state == State.SMALL
    ax.scatter(s[small], h[small], s=0.4, c=SMALL_COLOUR, rasterized=True)
    bnd = state == State.BOUNDARY
    ax.scatter(s[bnd], h[bnd], s=0.6, c=BOUNDARY_COLOUR, rasterized=True)
    ax.set_xlabel("distance along the pass [m]")
    ax.set_ylabel("height above ground [m]")
    ax.set_title(
        f"Row pass {p.row.row_id}: a colour per tree, small trees orange, boundaries red, gaps grey"
    )
    ax.set_xlim(f.s0_m, f.s0_m + f.height.shape[0] * f.slice_width_m)
    fig.tight_layout()
    return fig


def matches_figure(tree_map: TreeMap, matches: dict[str, NDArray[Any]]) -> Any:
    """Matched map tree (its position in the map's row order) and probability per observation."""
    plt = _plt()
    t = tree_map.trees
    pos = {int(tid): k for k, tid in enumerate(t.tree_id)}
    tree_id = np.asarray(matches["tree_id"], dtype=np.int64)
    idx = np.array([pos.get(int(x), -1) for x in tree_id])
    prob = np.asarray(matches["probability"], dtype=np.float64)
    obs = np.arange(tree_id.size)
    fig, (ax_t, ax_p) = plt.subplots(2, 1, figsize=(12, 5), sharex=True)
    sc = ax_t.scatter(obs, idx, c=prob, cmap="viridis", vmin=0, vmax=1, s=12)
    for r0 in tree_map.row_starts:
        ax_t.axhline(r0 - 0.5, color=GAP_COLOUR, lw=0.5)
    ax_t.set_ylabel("matched map tree (row order)")
    fig.colorbar(sc, ax=ax_t, label="probability")
    ax_p.plot(obs, prob, color="black", lw=0.8)
    ax_p.set_ylim(0, 1.02)
    ax_p.set_ylabel("probability")
    ax_p.set_xlabel("observed tree (observation order)")
    ax_t.set_title(
        f"{tree_id.size} observed trees matched to {tree_map.n_trees} map trees "
        f"({int((prob > 0.9).sum())} with probability > 0.9)"
    )
    fig.tight_layout()
    return fig


def plan_figure(tree_map: TreeMap) -> Any:
    """Plan view: row passes (lines) and trees (points sized by width, coloured by height)."""
    plt = _plt()
    t = tree_map.trees
    fig, ax = plt.subplots(figsize=(8, 8))
    for path in tree_map.rows.paths:
        ax.plot(path[:, 0], path[:, 1], color=GAP_COLOUR, lw=0.8)
    sc = ax.scatter(
        t.x, t.y, c=t.height, s=4 + 4 * t.width, cmap="YlGn", edgecolors="k", linewidths=0.2
    )
    fig.colorbar(sc, ax=ax, label="height [m]")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    fig.tight_layout()
    return fig


def read_matches(path: str | Path) -> dict[str, NDArray[Any]]:
    """MATCHES.csv as columns (tree_id, probability and the rest), one-line errors on bad files."""
    import csv

    path = Path(path)
    if not path.is_file():
        raise InputError(path, "no such file")
    with path.open(newline="", encoding="utf-8-sig") as fh:
        rows = list(csv.DictReader(fh))
    if rows and not {"tree_id", "probability"} <= set(rows[0]):
        raise InputError(path, "not a MATCHES.csv (needs columns tree_id, probability)")
    try:
        return {
            "tree_id": np.array([int(r["tree_id"]) for r in rows], dtype=np.int64),
            "probability": np.array([float(r["probability"]) for r in rows]),
            "obs_id": np.array(
                [int(r.get("obs_id") or k) for k, r in enumerate(rows)], dtype=np.int64
            ),
        }
    except ValueError as exc:
        raise InputError(path, f"unreadable value ({exc})") from None
