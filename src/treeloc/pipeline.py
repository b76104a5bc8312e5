"""The composer: survey -> row passes -> slices -> segmentation -> trees (paper 3.1-3.2).

Every stage is a function of arrays; files are read and written by :mod:`treeloc.io` only.
:func:`map_survey` maps a survey held in memory; :func:`map_survey_stream` maps one read in
chunks (a :class:`PointStream`), processing each row pass as soon as its points are complete, so
that memory grows with the longest pass rather than with the survey. Both give the same trees.
"""

from __future__ import annotations

import contextlib
import logging
import os
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from treeloc.config import TreeConfig, TreelocConfig, TrunkMethod
from treeloc.ground import height_above_ground
from treeloc.rows import (
    RowPass,
    estimate_line_offset,
    find_row_passes,
    on_trunk_columns,
    pass_point_indices,
    row_coordinates,
)
from treeloc.segment import Segmentation, segment_row, trunk_positions
from treeloc.signatures import Signatures
from treeloc.slices import (
    SliceConfig,
    SliceFeatures,
    compute_slices,
    difference_of_moving_averages,
    slice_of,
)
from treeloc.survey import Survey, Trajectory
from treeloc.treemap import TREE_COLUMNS, TreeTable

#: ``progress(iterable, label, total)`` -> the iterable, wrapped in a progress bar (total may
#: be None: unknown)
Progress = Callable[[Iterable[Any], str, int | None], Iterable[Any]]


def _no_progress(it: Iterable[Any], _label: str, _total: int | None) -> Iterable[Any]:
    return it


log = logging.getLogger(__name__)

#: cores this process may run on (its CPU affinity where the system tells it)
CORES = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
#: threads mapping the complete passes of a point stream while its reading goes on (the
#: stages' kernels release the GIL; each pass is mapped alone, so the results do not depend
#: on the number)
PASS_THREADS = min(2, CORES)
#: how late (s) a point may come in a stream in time order: a pass is complete, and is mapped,
#: once a chunk starts after its end or reaches this far past it (a point that comes later
#: still for a pass already mapped makes the survey be read again, every pass kept)
PASS_LATE_S = 1.0
#: complete passes a stream holds at most, mapped or waiting to be (their points in memory):
#: while fewer, the reading goes on at once, and a LAZ decoder keeps its core to itself
#: (``decoding_cores``); once this many, the reading waits and every core maps passes
PASSES_IN_HAND = 4 * PASS_THREADS


@dataclass(frozen=True)
class PassResult:
    """What one row pass yields.

    Attributes
    ----------
    row : the pass.
    line_offset_m : lateral offset of the scanned line (estimated).
    features : per-slice height, volume and difference of moving averages.
    segmentation : per-slice states and segments.
    point_index : (n,) indices (into the survey) of the points kept in the pass's band.
    point_s, point_lateral, point_height : (n,) their row coordinates and height above ground.
    point_slice : (n,) slice of each kept point (-1 outside the pass).
    point_trunk : (n,) whether each kept point lies on a column that rises like a trunk
        (:func:`treeloc.rows.on_trunk_columns`).
    n_band_points : n, the points kept in the band (also when the per-point arrays are dropped,
        as :func:`map_survey_stream` drops them).
    trunks_m : (E,) along-row positions (m) of the trunks seen in the pass
        (:func:`treeloc.segment.trunk_positions`), the segmentation's trunk evidence (kept when
        the per-point arrays are dropped).
    """

    row: RowPass
    line_offset_m: float
    features: SliceFeatures
    segmentation: Segmentation
    point_index: NDArray[np.int64]
    point_s: NDArray[np.float64]
    point_lateral: NDArray[np.float64]
    point_height: NDArray[np.float64]
    point_slice: NDArray[np.int64]
    point_trunk: NDArray[np.bool_]
    n_band_points: int = -1
    trunks_m: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))

    def __post_init__(self) -> None:
        if self.n_band_points < 0:
            object.__setattr__(self, "n_band_points", int(self.point_index.size))


@dataclass(frozen=True)
class SurveyTrees:
    """The mapping pipeline's result for one survey.

    Attributes
    ----------
    survey : the survey; from :func:`map_survey_stream` its trajectory, origin, sensor side and
        sources, with no points (they were never all held).
    passes : the processed row passes; from :func:`map_survey_stream` without their per-point
        arrays (``point_*`` empty).
    trees : the trees, ids in (pass, index) order.
    config : the settings used.
    timings : seconds per stage.
    n_points : points read.
    """

    survey: Survey
    passes: list[PassResult]
    trees: TreeTable
    config: TreelocConfig
    timings: dict[str, float] = field(default_factory=dict)
    n_points: int = 0


def fill_unobserved_slices(f: SliceFeatures, cfg: SliceConfig) -> SliceFeatures:
    """Interpolate slices that no scan reached (uneven sampling), not slices that saw a gap.

    A slice of the band with no return at all, not even from the ground, was not observed: the
    vehicle moved more than a slice between two scans. Runs of such slices up to ``cfg.max_fill_m``
    long take height and volume linearly interpolated from their observed neighbours; the
    difference of moving averages is recomputed. Observed slices are untouched.
    """
    seen = f.n_points > 0
    if seen.all() or not seen.any():
        return f
    t = np.arange(seen.size)
    unseen_run = np.zeros(seen.size, dtype=np.int64)
    edges = np.flatnonzero(
        np.diff(np.concatenate([[1], (~seen).astype(np.int8), [1]]).astype(np.int8)) != 0
    )
    for a, b in zip(edges[0::2], edges[1::2], strict=False):
        unseen_run[a:b] = b - a
    fill = ~seen & (unseen_run * f.slice_width_m <= cfg.max_fill_m)
    fill &= (t > np.flatnonzero(seen)[0]) & (t < np.flatnonzero(seen)[-1])
    if not fill.any():
        return f
    height = f.height.copy()
    volume = f.volume.copy()
    height[fill] = np.interp(t[fill], t[seen], f.height[seen])
    volume[fill] = np.interp(t[fill], t[seen], f.volume[seen])
    dma = difference_of_moving_averages(volume, seen | fill, cfg)
    return SliceFeatures(
        s0_m=f.s0_m,
        slice_width_m=f.slice_width_m,
        height=height,
        volume=volume,
        dma=dma,
        n_points=f.n_points,
    )


def process_pass(
    survey: Survey,
    row: RowPass,
    idx: NDArray[np.int64],
    cfg: TreelocConfig,
    parallel: bool = True,
) -> PassResult:
    """Stages 1-3 for one pass: row coordinates, ground, band, slices, segmentation
    (``parallel``: the per-point kernel on numba's threads, for a pass mapped alone; False
    where passes are mapped side by side in threads; the same numbers either way)."""
    contiguous = idx.size > 0 and int(idx[-1]) - int(idx[0]) + 1 == idx.size
    xyz = survey.xyz[idx[0] : idx[-1] + 1] if contiguous else survey.xyz[idx]  # a view if it can
    t = survey.gps_time[idx[0] : idx[-1] + 1] if contiguous else survey.gps_time[idx]
    # 1. Along-row and lateral coordinates from the vehicle's own smoothed path (each point's
    #    search starts from its scan's pose, found by its time).
    s, lateral = row_coordinates(xyz[:, :2], row, survey.sensor_side, t, parallel)
    # Height above a ground model of the pass, not raw z (terrain slopes and undulates).
    height, _ground = height_above_ground(s, lateral, xyz[:, 2], cfg.ground)
    # Keep the scanned line: a lateral band on the sensor side, estimated from the data.
    offset = cfg.rows.line_offset_m or estimate_line_offset(s, lateral, height, cfg.rows)
    band = (lateral > cfg.rows.band_near_m) & (lateral < cfg.rows.band_far_factor * offset)
    band &= (s >= 0.0) & (s <= row.length_m)
    s_band, lateral_band, height_band = s[band], lateral[band], height[band]
    # 2. Slices of 0.2 m: max height, occupied-voxel volume, difference of moving averages.
    features = compute_slices(
        s_band, lateral_band, height_band, cfg.slices, s_range=(0.0, row.length_m)
    )
    features = fill_unobserved_slices(features, cfg.slices)
    trunk = on_trunk_columns(s_band, lateral_band, height_band, cfg.rows)
    trunks_m = trunk_positions(s_band, lateral_band, height_band, trunk, offset, cfg.trees)
    # 3. Explicit-duration HSMM segmentation into tree / gap / boundary / small tree (ours: the
    #    trunks seen weigh the tree segments, SegmentationConfig.trunk_evidence).
    segmentation = segment_row(features, cfg.segmentation, trunks_m)
    return PassResult(
        row=row,
        line_offset_m=float(offset),
        features=features,
        segmentation=segmentation,
        point_index=idx[band],
        point_s=s_band,
        point_lateral=lateral_band,
        point_height=height_band,
        point_slice=np.asarray(slice_of(s_band, features), dtype=np.int64),
        point_trunk=trunk,
        trunks_m=trunks_m,
    )


def pass_trees(
    p: PassResult, survey: Survey, sensor_side: int, cfg: TreeConfig | None = None
) -> dict[str, NDArray[np.generic] | list[NDArray[np.float64]]]:
    """Stage 4: each tree or small-tree segment becomes a tree with its signatures."""
    cfg = cfg or TreeConfig()
    f = p.features
    starts, stops, small = p.segmentation.trees()
    k = starts.shape[0]
    key = p.point_slice
    if key.size and int(key.min()) >= 0 and int(key.max()) < 1 << 16:
        key = key.astype(np.uint16)  # the same stable order, by numpy's radix sort (~5x faster)
    order = np.argsort(key, kind="stable")
    sorted_slice = p.point_slice[order]
    lo = np.searchsorted(sorted_slice, starts, side="left")
    hi = np.searchsorted(sorted_slice, stops, side="left")
    n_points = (hi - lo).astype(np.int64)
    mean_time = np.empty(k)
    segments = [order[lo[i] : hi[i]] for i in range(k)]
    for i, sel in enumerate(segments):
        mean_time[i] = float(survey.gps_time[p.point_index[sel]].mean()) if sel.size else np.nan
    centre = f.s0_m + 0.5 * (starts + stops) * f.slice_width_m
    if cfg.trunk_method is TrunkMethod.COLUMN:
        s_trunk, l_trunk = column_trunks(
            p.point_s, p.point_lateral, p.point_height, segments, centre, p.line_offset_m, cfg
        )
    else:
        s_trunk, l_trunk = _rising_trunks(p, segments, centre, cfg)
    xy = p.row.to_xy(s_trunk, l_trunk, sensor_side)
    heights = [f.height[a:b].astype(np.float64) for a, b in zip(starts, stops, strict=True)]
    volumes = [f.volume[a:b].astype(np.float64) for a, b in zip(starts, stops, strict=True)]
    return {
        "x": xy[:, 0],
        "y": xy[:, 1],
        "s_m": s_trunk,
        "width": (stops - starts) * f.slice_width_m,
        "height": np.array([h.max() if h.size else 0.0 for h in heights]),
        "volume": np.array([v.sum() for v in volumes]),
        "n_points": n_points,
        "small": small.astype(bool),
        "time": mean_time,
        "slice_start": starts.astype(np.int64),
        "slice_stop": stops.astype(np.int64),
        "heights": heights,
        "volumes": volumes,
    }


def _rising_trunks(
    p: PassResult, segments: list[NDArray[np.int64]], centre: NDArray[np.float64], cfg: TreeConfig
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``TrunkMethod.RISING``: per segment, the largest group of hits on rising columns."""
    s_trunk = np.empty(len(segments))
    l_trunk = np.empty(len(segments))
    for i, sel in enumerate(segments):
        h = p.point_height[sel]
        trunk = (h > cfg.trunk_band_m[0]) & (h < cfg.trunk_band_m[1])
        trunk &= np.abs(p.point_lateral[sel] - p.line_offset_m) < cfg.trunk_lateral_m
        # Low branches in front of the trunk do not rise like it: keep the hits that do.
        rising = trunk & p.point_trunk[sel]
        if cfg.trunk_rising_only and np.count_nonzero(rising) >= cfg.trunk_min_hits:
            s_trunk[i], l_trunk[i] = _largest_trunk(
                p.point_s[sel][rising],
                p.point_lateral[sel][rising],
                cfg.trunk_split_m,
                cfg.trunk_max_radius_m if cfg.trunk_near_face else 0.0,
            )
        elif np.count_nonzero(trunk) >= cfg.trunk_min_hits:
            s_trunk[i] = float(np.median(p.point_s[sel][trunk]))
            l_trunk[i] = float(np.median(p.point_lateral[sel][trunk]))
        else:
            s_trunk[i] = centre[i]
            l_trunk[i] = p.line_offset_m
    return s_trunk, l_trunk


def _largest_trunk(
    s: NDArray[np.float64],
    lateral: NDArray[np.float64],
    split_m: float,
    max_radius_m: float = 0.0,
) -> tuple[float, float]:
    """Mean position of the largest group of trunk hits (groups split by gaps > ``split_m``).

    A segment may hold more than one trunk (crowns that touch): the one with most hits wins.
    Within it, the mean and not the median: a trunk's hits lie on a few scan lines across it,
    and the median of such clustered values jumps from one line to the next on a lost hit.
    With ``max_radius_m > 0`` the hits are taken as the sensor-facing half of a round trunk
    whose radius is half their along-row extent, at most ``max_radius_m`` (a wider group holds
    more than the trunk): scan lines cross it evenly along the row, so the hits lie on average
    ``pi / 4`` of the radius in front of its centre, which is put there.
    """
    order = np.argsort(s, kind="stable")
    s, lateral = s[order], lateral[order]
    group = np.r_[0, np.cumsum(np.diff(s) > split_m)]
    best = int(np.argmax(np.bincount(group)))
    keep = group == best
    lat = float(lateral[keep].mean())
    if max_radius_m > 0:
        radius = min(0.5 * float(s[keep].max() - s[keep].min()), max_radius_m)
        lat += 0.25 * np.pi * radius
    return float(s[keep].mean()), lat


@dataclass(frozen=True)
class TrunkColumns:
    """A segment's candidate trunk windows (see ``TreeConfig``), most hits first.

    ``s_m``, ``lateral_m`` : (K,) mean along-row and lateral of each window's hits (m);
    ``n_hits`` : (K,) their number; ``lo_m``, ``hi_m`` : (K,) the along-row bounds of its window.
    """

    s_m: NDArray[np.float64]
    lateral_m: NDArray[np.float64]
    n_hits: NDArray[np.int64]
    lo_m: NDArray[np.float64]
    hi_m: NDArray[np.float64]


def _trunk_candidates(
    s: NDArray[np.float64],
    lateral: NDArray[np.float64],
    height: NDArray[np.float64],
    segments: list[NDArray[np.int64]],
    line_m: float,
    lateral_max_m: float,
    cfg: TreeConfig,
) -> list[TrunkColumns]:
    """:func:`trunk_columns` of each segment's points within ``lateral_max_m`` of ``line_m``
    (one numba call for the pass: :func:`treeloc._trees_kernels.trunk_candidates`)."""
    from treeloc._trees_kernels import trunk_candidates

    g = cfg.trunk_grid_m
    sizes = np.array([sel.size for sel in segments], dtype=np.int64)
    offsets = np.zeros(len(segments) + 1, dtype=np.int64)
    np.cumsum(sizes, out=offsets[1:])
    points = np.concatenate(segments).astype(np.int64) if segments else np.zeros(0, np.int64)
    c_s, c_l, c_n, c_lo, c_hi, c_off = trunk_candidates(
        np.ascontiguousarray(s, dtype=np.float64),
        np.ascontiguousarray(lateral, dtype=np.float64),
        np.ascontiguousarray(height, dtype=np.float64),
        points,
        offsets,
        float(line_m),
        float(lateral_max_m),
        float(cfg.trunk_band_m[0]),
        float(cfg.trunk_band_m[1]),
        float(g),
        float(cfg.trunk_cover_bin_m),
        float(cfg.trunk_min_cover),
        int(cfg.trunk_min_hits),
        float(cfg.trunk_max_foot_m),
        max(int(round(cfg.trunk_window_along_m / g)), 0),
        max(int(round(cfg.trunk_window_lateral_m / g)), 0),
    )
    return [
        TrunkColumns(c_s[a:b], c_l[a:b], c_n[a:b], c_lo[a:b], c_hi[a:b])
        for a, b in zip(c_off[:-1], c_off[1:], strict=True)
    ]


def trunk_columns(
    s: NDArray[np.float64],
    lateral: NDArray[np.float64],
    height: NDArray[np.float64],
    cfg: TreeConfig | None = None,
) -> TrunkColumns:
    """Windows over the trunk-band hits ``s, lateral, height`` (m) of one segment that look
    like a trunk: their hits fill ``trunk_min_cover`` of the band's height bins, one lies
    below ``trunk_max_foot_m``, at least ``trunk_min_hits`` of them (``TreeConfig``).

    Windows of ``2 trunk_window_along_m`` x ``2 trunk_window_lateral_m`` are centred on the
    cells of a ``trunk_grid_m`` grid from the hits' smallest ``s`` and lateral; a candidate's
    ``s_m``, ``lateral_m`` are its hits' means, most hits first (ties in grid order).
    """
    cfg = cfg or TreeConfig()
    idx = [np.arange(np.asarray(s).shape[0], dtype=np.int64)]
    return _trunk_candidates(s, lateral, height, idx, 0.0, np.inf, cfg)[0]


def column_trunks(
    s: NDArray[np.float64],
    lateral: NDArray[np.float64],
    height: NDArray[np.float64],
    segments: list[NDArray[np.int64]],
    centre_m: NDArray[np.float64],
    line_offset_m: float,
    cfg: TreeConfig | None = None,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``TrunkMethod.COLUMN``: the trunk ``(s, lateral)`` (m) of each segment of a pass.

    ``s, lateral, height`` are the pass's points (row coordinates, height above ground),
    ``segments`` the indices of each segment's points, ``centre_m`` the segments' centres
    along the row and ``line_offset_m`` the estimated lateral of the scanned line. The pass's
    trunk line is the median lateral of the segments' best candidates (:func:`trunk_columns`
    within ``trunk_lateral_m`` of the line offset, which may be off by a trunk's depth or
    more); a segment's trunk is its candidate with most hits within ``trunk_line_tolerance_m``
    of that line, else its best candidate behind the line if that has
    ``trunk_off_line_min_hits_ratio`` times the median hits of the pass's trunks on the line,
    else (a hidden trunk) its centre on the line.
    """
    from treeloc._trees_kernels import window_extent

    cfg = cfg or TreeConfig()
    s, lateral, height = (np.ascontiguousarray(a, dtype=np.float64) for a in (s, lateral, height))
    cols = _trunk_candidates(s, lateral, height, segments, line_offset_m, cfg.trunk_lateral_m, cfg)
    firsts = np.array([c.lateral_m[0] for c in cols if c.n_hits.size])
    line = float(np.median(firsts)) if firsts.size >= 3 else float(line_offset_m)
    s_trunk = np.asarray(centre_m, dtype=np.float64).copy()
    l_trunk = np.full(len(segments), line)
    chosen: list[int] = []
    for c in cols:
        on_line = np.flatnonzero(np.abs(c.lateral_m - line) < cfg.trunk_line_tolerance_m)
        chosen.append(int(on_line[0]) if on_line.size else -1)
    # A segment with no candidate on the line takes its best one behind the line (within
    # ``trunk_lateral_m``) if it has as many hits as the pass's trunks have: a trunk planted
    # off the line. In front of the line, low canopy hangs between the sensor and the trunks.
    typical = [c.n_hits[b] for c, b in zip(cols, chosen, strict=True) if b >= 0]
    ratio = cfg.trunk_off_line_min_hits_ratio
    strong = float(np.median(typical)) * ratio if typical and ratio > 0 else np.inf
    for i, (sel, c) in enumerate(zip(segments, cols, strict=True)):
        b = chosen[i]
        if b < 0:
            behind = np.flatnonzero((c.lateral_m > line) & (c.n_hits >= strong))
            b = int(behind[0]) if behind.size else -1
        if b < 0:
            continue
        s_trunk[i], l_trunk[i] = c.s_m[b], c.lateral_m[b]
        if cfg.trunk_near_face:  # the hits of its window, over its whole band
            extent = window_extent(
                s,
                lateral,
                height,
                np.asarray(sel, dtype=np.int64),
                float(c.lo_m[b]),
                float(c.hi_m[b]),
                float(c.lateral_m[b]),
                cfg.trunk_window_lateral_m + cfg.trunk_grid_m,
                float(cfg.trunk_band_m[0]),
                float(cfg.trunk_band_m[1]),
            )
            if extent >= 0.0:
                l_trunk[i] += 0.25 * np.pi * min(0.5 * extent, cfg.trunk_max_radius_m)
    return s_trunk, l_trunk


def build_tree_table(
    per_pass: list[dict[str, NDArray[np.generic] | list[NDArray[np.float64]]]], rows: list[int]
) -> TreeTable:
    """Concatenate the passes' trees into one table with ids in (row, index) order."""
    # every column of a tree but its ids (assigned below)
    cols = tuple(c for c in TREE_COLUMNS if c not in ("tree_id", "row_id", "index"))
    dtypes = {
        "n_points": np.int64,
        "small": np.bool_,
        "slice_start": np.int64,
        "slice_stop": np.int64,
    }
    out: dict[str, NDArray[np.generic]] = {}
    for c in cols:
        parts = [np.asarray(d[c]) for d in per_pass]
        out[c] = (
            np.concatenate(parts).astype(dtypes.get(c, np.float64))
            if parts
            else np.empty(0, dtypes.get(c, np.float64))
        )
    row_id = (
        np.concatenate(
            [np.full(len(d["x"]), r, dtype=np.int64) for d, r in zip(per_pass, rows, strict=True)]
        )
        if per_pass
        else np.empty(0, np.int64)
    )
    index = (
        np.concatenate([np.arange(len(d["x"]), dtype=np.int64) for d in per_pass])
        if per_pass
        else np.empty(0, np.int64)
    )
    heights: list[NDArray[np.float64]] = [h for d in per_pass for h in d["heights"]]  # type: ignore[union-attr]
    volumes: list[NDArray[np.float64]] = [v for d in per_pass for v in d["volumes"]]  # type: ignore[union-attr]
    return TreeTable(
        tree_id=np.arange(row_id.shape[0], dtype=np.int64),
        row_id=row_id,
        index=index,
        height_signature=Signatures.from_list(heights),
        volume_signature=Signatures.from_list(volumes),
        **out,  # type: ignore[arg-type]
    )


def map_survey(
    survey: Survey, cfg: TreelocConfig | None = None, progress: Progress | None = None
) -> SurveyTrees:
    """Survey -> trees: the whole mapping pipeline (paper 3.1-3.2).

    Parameters
    ----------
    survey : points and trajectory (see :func:`treeloc.io.survey.load_survey`).
    cfg : settings; paper defaults if None.
    progress : optional wrapper ``progress(iterable, label, total)`` for a progress bar.
    """
    cfg = cfg or TreelocConfig()
    progress = progress or _no_progress
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    if not survey.gps_time.flags.c_contiguous:
        # A strided view (e.g. into LAS point records) costs a copy on every search: copy once.
        survey = replace(survey, gps_time=np.ascontiguousarray(survey.gps_time))
    # 3.1 Rows: passes of near-constant heading, one gear each; points of turns and stops are
    #     dropped.
    rows = find_row_passes(survey.trajectory, cfg.rows)
    indices = pass_point_indices(survey.gps_time, rows)
    timings["rows"] = time.perf_counter() - t0
    log.info("segmenting %d row passes", len(rows))
    passes: list[PassResult] = []
    for k in progress(range(len(rows)), "row passes", len(rows)):
        idx = indices[k]
        if idx.size == 0:
            log.debug("pass %d: no points, skipped", rows[k].row_id)
            continue
        passes.append(process_pass(survey, rows[k], idx, cfg))
        seg = passes[-1].segmentation
        log.debug(
            "pass %d: %.1f m, gear %+d, %d points, %d slices, %d segments",
            rows[k].row_id,
            float(rows[k].path_s[-1]) if rows[k].path_s.size else 0.0,
            rows[k].gear,
            idx.size,
            seg.states.size,
            seg.start.size,
        )
    timings["passes"] = time.perf_counter() - t0 - timings["rows"]
    t1 = time.perf_counter()
    # 3.2 Characterisation: one tree per tree/small segment, with its height signature.
    per_pass = [pass_trees(p, survey, survey.sensor_side, cfg.trees) for p in passes]
    trees = build_tree_table(per_pass, [p.row.row_id for p in passes])
    timings["trees"] = time.perf_counter() - t1
    log.info(
        "%d trees (%d small) in %d passes; rows %.1f s, passes %.1f s, trees %.1f s",
        len(trees),
        int(trees.small.sum()),
        len(passes),
        timings["rows"],
        timings["passes"],
        timings["trees"],
    )
    return SurveyTrees(survey, passes, trees, cfg, timings, len(survey))


# --------------------------------------------------------------------------- streaming


class PointStream(Protocol):
    """A survey whose points are read in chunks (e.g. :func:`treeloc.io.stream.open_stream`).

    The trajectory is known before any point is read. ``chunks()`` reads the points from the
    start each time it is called and yields ``(xyz (n, 3), gps_time (n,))`` float64 chunks,
    ``xyz`` relative to ``origin``, in time order or nearly so (see :func:`map_survey_stream`).
    ``sensor_side`` may be None until the chunks read so far decide it (a bag's mounting); it is
    an int once ``chunks()`` is exhausted. ``n_chunks`` is the number of chunks, or None. A
    stream may say how many cores its reading keeps busy until the last chunk
    (``decoding_cores``, e.g. 1 for a LAZ decoder; 0 if it has no such attribute): where the
    process has too few cores for those and every pass thread, fewer passes are mapped at a
    time until then.
    """

    @property
    def trajectory(self) -> Trajectory: ...

    @property
    def origin(self) -> NDArray[np.float64]: ...

    @property
    def sources(self) -> tuple[str, ...]: ...

    @property
    def sensor_side(self) -> int | None: ...

    @property
    def n_chunks(self) -> int | None: ...

    def chunks(self) -> Iterator[tuple[NDArray[np.float64], NDArray[np.float64]]]: ...


@dataclass(frozen=True)
class ArrayStream:
    """A survey held in memory as a :class:`PointStream` of ``chunk_points`` points a chunk."""

    survey: Survey
    chunk_points: int = 1 << 20

    @property
    def trajectory(self) -> Trajectory:
        return self.survey.trajectory

    @property
    def origin(self) -> NDArray[np.float64]:
        return self.survey.origin

    @property
    def sources(self) -> tuple[str, ...]:
        return self.survey.sources

    @property
    def sensor_side(self) -> int:
        return self.survey.sensor_side

    @property
    def n_chunks(self) -> int:
        return -(-len(self.survey) // self.chunk_points)

    def chunks(self) -> Iterator[tuple[NDArray[np.float64], NDArray[np.float64]]]:
        for a in range(0, len(self.survey), self.chunk_points):
            b = a + self.chunk_points
            yield self.survey.xyz[a:b], self.survey.gps_time[a:b]


class _LatePoint(Exception):
    """A point arrived for a row pass already processed: the stream is not in time order."""


def _timed(it: Iterable[Any], timings: dict[str, float], key: str) -> Iterator[Any]:
    """``it``, adding the seconds spent waiting for its items to ``timings[key]``."""
    source = iter(it)
    while True:
        t0 = time.perf_counter()
        try:
            item = next(source)
        except StopIteration:
            timings[key] += time.perf_counter() - t0
            return
        timings[key] += time.perf_counter() - t0
        yield item


def _without_points(p: PassResult) -> PassResult:
    """The pass without its per-point arrays (what the map needs: features, segmentation)."""
    empty_i, empty_f = np.empty(0, np.int64), np.empty(0, np.float64)
    return replace(
        p,
        point_index=empty_i,
        point_s=empty_f,
        point_lateral=empty_f,
        point_height=empty_f,
        point_slice=empty_i,
        point_trunk=np.empty(0, np.bool_),
    )


def _as_slice(idx: NDArray[np.int64]) -> NDArray[np.int64] | slice:
    """``idx`` as a slice when it is a run of consecutive indices (a copy by slice is faster)."""
    if idx.size and int(idx[-1]) - int(idx[0]) + 1 == idx.size:
        return slice(int(idx[0]), int(idx[-1]) + 1)
    return idx


def map_survey_stream(
    points: PointStream,
    cfg: TreelocConfig | None = None,
    progress: Progress | None = None,
    after_reading: Callable[[], None] | None = None,
) -> SurveyTrees:
    """Survey -> trees, reading the points in chunks (paper 3.1-3.2; same trees as
    :func:`map_survey` on the whole survey).

    Row passes come from the trajectory alone, so they are found first; then each chunk's
    points are assigned to passes by time (points of turns and stops are dropped at once) and
    a pass is processed -- row coordinates, ground, slices, segmentation, trees -- as soon as a
    chunk starts after its end or reaches :data:`PASS_LATE_S` past it. Peak memory is then
    about the chunks that hold the points of the passes not yet processed (a pass keeps views
    of its chunks), not the survey's. Points out of time order within a pass are sorted
    (stably, as :func:`treeloc.io.survey.load_survey` sorts); a point that arrives for a pass
    already processed means the stream is not in time order, and the survey is read again with
    every pass kept until the end (memory then grows with the survey's pass points).

    Parameters
    ----------
    points : the survey's trajectory and its points in chunks.
    cfg : settings; paper defaults if None.
    progress : optional wrapper ``progress(iterable, label, total)`` for a progress bar over
        the chunks read.
    after_reading : called once the last chunk has been read, while the last passes are
        mapped (the reading's cores are free): e.g. to start the output's own work. Called
        again if the survey is read again (points out of time order).

    Returns
    -------
    SurveyTrees : trees and passes as :func:`map_survey` gives them; the passes without their
        per-point arrays and the survey without its points (see :class:`SurveyTrees`).
    """
    cfg = cfg or TreelocConfig()
    timings = {"rows": 0.0, "read": 0.0, "passes": 0.0, "trees": 0.0}
    t0 = time.perf_counter()
    # 3.1 Rows: passes of near-constant heading, from the trajectory alone.
    rows = find_row_passes(points.trajectory, cfg.rows)
    timings["rows"] = time.perf_counter() - t0
    try:
        done, n_points = _stream_passes(
            points, rows, cfg, progress, timings, in_order=True, after_reading=after_reading
        )
    except _LatePoint:
        timings.update(read=0.0, passes=0.0)
        done, n_points = _stream_passes(
            points, rows, cfg, progress, timings, in_order=False, after_reading=after_reading
        )
    side = points.sensor_side
    if side is None:
        raise ValueError("the point stream never decided the sensor side")
    t1 = time.perf_counter()
    # 3.2 Characterisation: the passes' trees, with ids in (pass, index) order.
    trees = build_tree_table([d for _, d in done], [p.row.row_id for p, _ in done])
    timings["trees"] += time.perf_counter() - t1
    survey = Survey(
        xyz=np.zeros((0, 3)),
        gps_time=np.zeros(0),
        trajectory=points.trajectory,
        origin=np.asarray(points.origin, dtype=np.float64),
        sensor_side=side,
        sources=tuple(points.sources),
    )
    log.info(
        "%d trees (%d small) in %d passes; rows %.1f s, passes %.1f s, trees %.1f s",
        len(trees),
        int(trees.small.sum()),
        len(done),
        timings["rows"],
        timings["passes"],
        timings["trees"],
    )
    return SurveyTrees(survey, [p for p, _ in done], trees, cfg, timings, n_points)


TreeColumns = dict[str, NDArray[np.generic] | list[NDArray[np.float64]]]


def _stream_passes(
    points: PointStream,
    rows: list[RowPass],
    cfg: TreelocConfig,
    progress: Progress | None,
    timings: dict[str, float],
    in_order: bool,
    after_reading: Callable[[], None] | None = None,
) -> tuple[list[tuple[PassResult, TreeColumns]], int]:
    """Read the stream once, processing each pass when complete (``in_order``) or at the end.

    Returns the processed passes (without point arrays) with their trees, in pass order, and
    the number of points read.
    """
    progress = progress or _no_progress
    buffers: list[list[tuple[NDArray[np.float64], NDArray[np.float64]]]] = [[] for _ in rows]
    processed = np.zeros(len(rows), dtype=bool)
    ends = np.array([r.t_end for r in rows])
    mapping: list[Future[tuple[PassResult, TreeColumns, float]]] = []  # in pass order
    complete = 0  # passes [0, complete) have all their points (in time order) ...
    first_open = 0  # ... and [0, first_open) are processed
    n_points = 0
    pool = ThreadPoolExecutor(max_workers=PASS_THREADS, thread_name_prefix="treeloc-pass")
    # The cores the reading keeps busy (a LAZ decoder) are left to it while it reads: the
    # passes it has made complete are mapped on the other cores meanwhile (where there are
    # too few for both), and on all of them once it is done, or while this thread waits for
    # passes (the reading then stops too).
    spare = CORES - int(getattr(points, "decoding_cores", 0))
    reading_limit = max(1, min(PASS_THREADS, spare))
    cores = _Cores(reading_limit)

    def on_a_core(*args: Any) -> tuple[PassResult, TreeColumns, float]:
        with cores.held():
            return _map_pass(*args)

    def process(k: int, side: int) -> None:
        processed[k] = True
        parts, buffers[k] = buffers[k], []
        if parts:
            mapping.append(pool.submit(on_a_core, parts, rows[k], points, side, cfg, n_points))
        # At most PASSES_IN_HAND passes in hand (their points in memory): wait for the oldest.
        if sum(not f.done() for f in mapping) > PASSES_IN_HAND:
            cores.set_limit(PASS_THREADS)
            while sum(not f.done() for f in mapping) > PASSES_IN_HAND:
                next(f for f in mapping if not f.done()).exception()
            cores.set_limit(reading_limit)

    def process_complete() -> None:
        nonlocal first_open
        side = points.sensor_side
        if side is None:
            return  # wait: the side decides every pass's lateral band
        for k in range(first_open, complete):
            process(k, side)
        first_open = max(first_open, complete)

    try:
        chunks = _timed(points.chunks(), timings, "read")
        for xyz, t in progress(chunks, "reading points", points.n_chunks):
            n = t.shape[0]
            n_points += n
            if n == 0 or not rows:
                continue
            # The chunk's points of each pass, as map_survey cuts them (a binary search on the
            # times of a chunk in time order: no per-point pass array).
            groups = [
                (k, _as_slice(i)) for k, i in enumerate(pass_point_indices(t, rows)) if i.size
            ]
            if in_order and any(processed[k] for k, _ in groups):
                raise _LatePoint
            for k, sel in groups:  # views of the chunk (a copy where the times interleave)
                buffers[k].append((xyz[sel], t[sel]))
            if in_order:
                # A pass is complete once a chunk starts after its end, or reaches PASS_LATE_S
                # past it.
                reached = max(float(t.min()), float(t.max()) - PASS_LATE_S)
                complete = max(complete, int(np.searchsorted(ends, reached, side="left")))
                process_complete()
        reading_limit = PASS_THREADS  # the reading is done: its cores map passes too
        cores.set_limit(reading_limit)
        if after_reading is not None:
            after_reading()
        complete = len(rows)
        process_complete()
        done: list[tuple[PassResult, TreeColumns]] = []
        for f in mapping:
            p, trees, seconds = f.result()
            done.append((p, trees))
            timings["passes"] += seconds
    finally:
        cores.set_limit(PASS_THREADS)  # stopped early: no pass waits for the reading's cores
        pool.shutdown(wait=True, cancel_futures=True)
    return done, n_points


class _Cores:
    """How many passes may be mapped at a time (a limit that can change while they run)."""

    def __init__(self, limit: int) -> None:
        self._limit = limit
        self._busy = 0
        self._changed = threading.Condition()

    def set_limit(self, limit: int) -> None:
        """From now on at most ``limit`` at a time (those running above it finish)."""
        with self._changed:
            self._limit = limit
            self._changed.notify_all()

    @contextlib.contextmanager
    def held(self) -> Iterator[None]:
        """Wait for a free core, and hold it for the block."""
        with self._changed:
            self._changed.wait_for(lambda: self._busy < self._limit)
            self._busy += 1
        try:
            yield
        finally:
            with self._changed:
                self._busy -= 1
                self._changed.notify_all()


def _map_pass(
    parts: list[tuple[NDArray[np.float64], NDArray[np.float64]]],
    row: RowPass,
    points: PointStream,
    side: int,
    cfg: TreelocConfig,
    n_read: int,
) -> tuple[PassResult, TreeColumns, float]:
    """One complete pass of a stream, from its points' chunks (handed on when ``n_read``
    points of the stream had been read): the pass (without its point arrays), its trees, and
    the seconds it took."""
    t_start = time.perf_counter()
    if len(parts) == 1:  # a view of its chunk, which it keeps alive until done
        xyz, t = parts[0]
    else:
        xyz = np.concatenate([x for x, _ in parts])
        t = np.concatenate([tt for _, tt in parts])
    del parts
    if not bool(np.all(t[1:] >= t[:-1])):
        order = np.argsort(t, kind="stable")
        xyz, t = xyz[order], t[order]
    # The pass's points as a survey of their own: the same stages, on the same numbers,
    # as map_survey runs on its slice of the whole survey.
    one = Survey(xyz, t, points.trajectory, points.origin, side)
    # Passes are mapped side by side (PASS_THREADS) and beside the LAZ decoding: each in its
    # thread alone, with no numba threads to contend with them for the cores.
    p = process_pass(one, row, np.arange(t.shape[0], dtype=np.int64), cfg, parallel=False)
    trees = pass_trees(p, one, side, cfg.trees)
    log.debug(
        "pass %d: %.1f m, gear %+d, %d points, %d slices, %d segments (handed on after %d "
        "points read)",
        row.row_id,
        float(row.path_s[-1]) if row.path_s.size else 0.0,
        row.gear,
        t.shape[0],
        p.segmentation.states.size,
        p.segmentation.start.size,
        n_read,
    )
    return _without_points(p), trees, time.perf_counter() - t_start
