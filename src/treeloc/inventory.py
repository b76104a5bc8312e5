"""The inventory update: a localised survey -> history rows, missing plants, new trees (ours).

``treeloc update`` localises a survey against the map (offline, :func:`treeloc.localise.
localise_trees`), then this module turns the matches into changes of the map:

1. Each query pass is tied to one side of one line of the map: the side (line, side of its
   axis) most of its confident matches (posterior >= ``match_min_probability``) fall on. Its
   matched trunks fix the local query-to-map transform along the pass
   (:func:`treeloc.alignment.fit_along_track`: the odometry frame drifts, so each stretch is
   aligned by its own neighbours).
2. History: a match whose observed trunk maps within ``plant_reach_m`` of its map tree is an
   observation of that tree (and plant); it is recorded with the survey id, its time, height,
   width, volume and posterior. Where the HMM's choice is elsewhere (a stretch matched one tree
   off, e.g. after a removed tree), the tree of the pass's side the trunk maps onto (within half
   the reach) is recorded instead, with the posterior mass the HMM left (``1 - p``).
3. Missing: a per-side tree of the pass's side that no observation of the survey matched, and
   whose expected position falls inside the query pass, is checked twice. The HMM's evidence:
   the smoothed matches passed it (the nearest matches before and after it along the pass are
   confident) and no observation was matched to it (``1 - `` its best posterior). The slice
   evidence: the query pass's slice heights within ``empty_window_m`` of where the tree's
   trunk maps to are below ``empty_height_m`` (a ramp between its two values). Their product
   is the probability the tree is gone from that side; a plant is missing when every side of
   it the survey passed says so (the smallest of its sides' probabilities).
4. New: an observation that explains no map tree (not recorded), lies within the mapped stretch
   of its side, has no present plant within ``plant_reach_m`` of its trunk in the map frame, and
   is not part of a mapped crown (its trunk outside every per-side tree's extent on that side,
   its own extent covering no present plant's trunk) is a tree the map does not have. New
   observations of one tree (seen from both sides) become one plant, and each side's one a
   per-side tree with its signature (mirrored when the query saw that side in reverse),
   inserted in order in the map pass of that side whose stretch holds it, so later surveys
   match it.

Nothing here knows files: :func:`update_inventory` returns an :class:`InventoryUpdate` that
:func:`treeloc.io.mapfile.apply_update` writes into the map.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from treeloc.alignment import AlongTrackSimilarity, fit_along_track
from treeloc.config import InventoryConfig
from treeloc.plants import PlantStatus, PlantTable, side_tree_extents
from treeloc.signatures import Signatures
from treeloc.treemap import TREE_COLUMNS, HistoryTable, TreeMap, TreeTable

if TYPE_CHECKING:
    from treeloc.localise import Matches
    from treeloc.pipeline import PassResult, SurveyTrees

__all__ = ["CHANGE_COLUMNS", "ChangeStatus", "Changes", "InventoryUpdate", "update_inventory"]

#: the columns of a :class:`Changes` table (CHANGES.csv), in file order
CHANGE_COLUMNS = ("plant_id", "status", "x", "y", "probability", "survey_id", "n_sides")


class ChangeStatus:
    """The values of ``Changes.status`` (CONTRACT: CHANGES.csv)."""

    MISSING = PlantStatus.MISSING.value
    NEW = "new"


@dataclass(frozen=True)
class Changes:
    """Changes against the map before the update, columnar (C,) each (CONTRACT: CHANGES.csv).

    ``status`` ``missing`` (a present plant the survey passed and did not see) or ``new`` (a
    tree the map did not have; ``plant_id`` its new id); ``x, y`` in the map's frame (m);
    ``probability`` how sure (module docstring); ``n_sides`` sides the survey saw a new plant
    from (0 for missing).
    """

    plant_id: NDArray[np.int64]
    status: NDArray[np.str_]
    x: NDArray[np.float64]
    y: NDArray[np.float64]
    probability: NDArray[np.float64]
    survey_id: NDArray[np.int64]
    n_sides: NDArray[np.int64]

    def __len__(self) -> int:
        return int(self.plant_id.shape[0])

    def column(self, name: str) -> NDArray[np.generic]:
        if name not in CHANGE_COLUMNS:
            raise KeyError(name)
        return np.asarray(getattr(self, name))


@dataclass(frozen=True)
class InventoryUpdate:
    """What one survey changes in a map (written by :func:`treeloc.io.mapfile.apply_update`).

    Attributes
    ----------
    survey_id : int
        The new survey's id (recording order).
    history : HistoryTable
        Its observations: matched per-side trees and the new trees.
    new_plants : PlantTable
        Plants the map did not have (status present).
    new_trees : TreeTable
        Their per-side trees, with new ids, their plant ids, the map pass they go into
        (``row_id``) and their position in it (``index``, the final order).
    row_orders : dict
        For each map pass that gains trees: (M,) int64 tree ids of the pass in their new order.
    status_plant_id, status_value : (U,) int64, (U,) str
        Existing plants whose status changes, and to what.
    changes : Changes
        The changes against the map before the update (CHANGES.csv).
    n_observed, n_localised_passes, n_passes : int
        Trees the survey saw, its passes tied to a side of the map, all its passes.
    time_start, time_end : float
        The survey's time span on its own clock (s).
    """

    survey_id: int
    history: HistoryTable
    new_plants: PlantTable
    new_trees: TreeTable
    row_orders: dict[int, NDArray[np.int64]]
    status_plant_id: NDArray[np.int64]
    status_value: NDArray[np.str_]
    changes: Changes
    n_observed: int
    n_localised_passes: int
    n_passes: int
    time_start: float
    time_end: float
    n_missing: int = field(init=False)
    n_new: int = field(init=False)

    def __post_init__(self) -> None:
        object.__setattr__(
            self, "n_missing", int(np.sum(self.changes.status == ChangeStatus.MISSING))
        )
        object.__setattr__(self, "n_new", int(np.sum(self.changes.status == ChangeStatus.NEW)))


@dataclass
class _PassTie:
    """A query pass tied to one side of a map line."""

    k: int  # position of the pass in query.passes
    obs: NDArray[np.int64]  # its observations (indices into query.trees), in order
    side_key: int  # line * 2 + (side > 0)
    align: AlongTrackSimilarity
    reversed: bool
    good: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))


def _group_starts(
    keys: NDArray[np.int64],
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]:
    """Stable order of ``keys``, the distinct keys, and their bounds in that order."""
    order = np.argsort(keys, kind="stable")
    uniq, start = np.unique(keys[order], return_index=True)
    bounds = np.append(start, keys.size).astype(np.int64)
    return order.astype(np.int64), uniq.astype(np.int64), bounds


def _tangent(p: PassResult, s: NDArray[np.float64]) -> NDArray[np.float64]:
    """(K, 2) unit direction of travel along a query pass at along-pass positions s (K,)."""
    path = p.row.path_xy
    ps = p.row.path_s
    ds = 0.5
    a = np.column_stack([np.interp(s - ds, ps, path[:, 0]), np.interp(s - ds, ps, path[:, 1])])
    b = np.column_stack([np.interp(s + ds, ps, path[:, 0]), np.interp(s + ds, ps, path[:, 1])])
    d = b - a
    n = np.hypot(d[:, 0], d[:, 1])
    fallback = np.array([np.cos(p.row.heading), np.sin(p.row.heading)]) * p.row.gear
    return np.where(n[:, None] > 1e-9, d / np.maximum(n, 1e-12)[:, None], fallback[None, :])


def _project_s(
    p: PassResult, xy: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Along-pass position (K,) of query-frame points (K, 2), and their distance to the path."""
    path = p.row.path_xy
    dist, k = cKDTree(path).query(xy)
    return p.row.path_s[k], dist


def _empty_probability(p: PassResult, s: float, half: float, lo: float, hi: float) -> float | None:
    """Slice evidence that nothing stands at along-pass position ``s`` (None: not covered)."""
    f = p.features
    n = f.height.shape[0]
    a = int(np.floor((s - half - f.s0_m) / f.slice_width_m))
    b = int(np.ceil((s + half - f.s0_m) / f.slice_width_m))
    if a < 0 or b > n or b <= a:
        return None
    seen = f.n_points[a:b] > 0
    if not seen.any():
        return None
    h = float(np.max(f.height[a:b][seen]))
    return float(np.clip((hi - h) / (hi - lo), 0.0, 1.0))


def update_inventory(
    tree_map: TreeMap,
    query: SurveyTrees,
    matches: Matches,
    survey_id: int,
    cfg: InventoryConfig | None = None,
) -> InventoryUpdate:
    """The changes a localised survey makes to a map (module docstring).

    Parameters
    ----------
    tree_map : TreeMap
        The map before the update (with plants and lines).
    query : SurveyTrees
        The survey's trees (:func:`treeloc.pipeline.map_survey`), in its own frame.
    matches : Matches
        Their matches to ``tree_map``'s per-side trees (offline, smoothed).
    survey_id : int
        Id of this survey.
    cfg : InventoryConfig, optional
        Default: the map's.

    Returns
    -------
    InventoryUpdate
    """
    cfg = cfg or tree_map.config.inventory
    mt, rows, plants, lines = tree_map.trees, tree_map.rows, tree_map.plants, tree_map.lines
    qt = query.trees
    reach = cfg.plant_reach_m
    row_pos = np.searchsorted(rows.row_id, mt.row_id)
    tree_key = rows.line_id[row_pos] * 2 + (rows.line_side[row_pos] > 0)
    m_along, m_lo, m_hi = side_tree_extents(mt, rows, lines, rows.line_id)
    mxy = np.column_stack([mt.x, mt.y])
    qxy = np.column_stack([qt.x, qt.y])
    plant_pos = plants.index_of(mt.plant_id)
    prob = np.asarray(matches.probability, dtype=np.float64)
    mtree = np.asarray(matches.tree, dtype=np.int64)
    conf = prob >= cfg.match_min_probability
    key_order, key_values, key_bounds = _group_starts(tree_key)

    def side_members(key: int) -> NDArray[np.int64]:
        j = int(np.searchsorted(key_values, key))
        if j >= key_values.size or key_values[j] != key:
            return np.zeros(0, np.int64)
        return key_order[key_bounds[j] : key_bounds[j + 1]]

    # 1. Tie each query pass to a side of the map and align it there.
    pass_of_row = {p.row.row_id: k for k, p in enumerate(query.passes)}
    ties: list[_PassTie] = []
    for rid in np.unique(qt.row_id).tolist():
        obs = np.flatnonzero(qt.row_id == rid)
        c = obs[conf[obs]]
        if c.size < cfg.pass_min_matches:
            continue
        keys, counts = np.unique(tree_key[mtree[c]], return_counts=True)
        side = int(keys[np.argmax(counts)])
        good = c[tree_key[mtree[c]] == side]
        if good.size < cfg.pass_min_matches:
            continue
        try:
            align = fit_along_track(
                qxy[good], mxy[mtree[good]], qt.s_m[good], prob[good], cfg.align_window_m
            )
        except ValueError:
            continue
        rev = bool(np.mean(matches.reversed[good]) > 0.5)
        ties.append(_PassTie(pass_of_row[int(rid)], obs, side, align, rev))

    # 2. History: matches whose trunk maps onto their map tree; where the HMM's choice does not,
    # the tree of the pass's side the trunk maps onto (a stretch matched one tree off).
    recorded = np.zeros(qt.tree_id.shape[0], dtype=bool)
    hist_tree = np.full(qt.tree_id.shape[0], -1, np.int64)
    hist_prob = np.zeros(qt.tree_id.shape[0])
    mapped = np.full((qt.tree_id.shape[0], 2), np.nan)
    for tie in ties:
        o = tie.obs
        mapped[o] = tie.align.apply(qxy[o], qt.s_m[o])
        resid = np.hypot(*(mapped[o] - mxy[mtree[o]]).T)
        ok = (tree_key[mtree[o]] == tie.side_key) & (resid <= reach)
        tie.good = o[ok & conf[o]]
        members = side_members(tie.side_key)
        target = np.where(ok, mtree[o], -1)
        p_rec = np.where(ok, prob[o], 0.0)
        if members.size and not ok.all():
            d, j = cKDTree(mxy[members]).query(mapped[o[~ok]])
            near = d <= 0.5 * reach
            target[~ok] = np.where(near, members[np.minimum(j, members.size - 1)], -1)
            # the HMM put the observation elsewhere: this tree has at most the rest of its mass
            p_rec[~ok] = np.where(near, 1.0 - prob[o[~ok]], 0.0)
        for j in np.flatnonzero(target >= 0).tolist():
            if not plants.present[plant_pos[target[j]]]:
                # at a missing plant: the same tree again, or a young one planted where it stood?
                if not _same_tree(tree_map, qt, int(o[j]), int(target[j]), tie.reversed, cfg):
                    target[j] = -1
        hit = target >= 0
        recorded[o[hit]] = True
        hist_tree[o[hit]] = target[hit]
        hist_prob[o[hit]] = p_rec[hit]
    hist_obs = np.flatnonzero(recorded)
    seen_tree = np.zeros(len(mt), dtype=bool)
    seen_tree[hist_tree[hist_obs]] = True

    # 3. Missing: per-side trees the survey passed and did not see.
    # the HMM's posterior that a tree was seen: of the observations matched to it that could be
    # it (their trunks map within reach; a neighbour matched to it by a shifted stretch is not)
    best_post = np.zeros(len(mt))
    plausible = np.isfinite(mapped[:, 0]) & (
        np.hypot(*(np.nan_to_num(mapped) - mxy[mtree]).T) <= reach
    )
    np.maximum.at(best_post, mtree[plausible], prob[plausible])
    lo_h, hi_h = cfg.empty_height_m
    side_prob: dict[int, list[float]] = {}  # plant position -> probabilities of its covered sides
    for tie in ties:
        p = query.passes[tie.k]
        members = side_members(tie.side_key)
        if members.size == 0 or tie.good.size == 0:
            continue
        g_along = m_along[mtree[tie.good]]
        g_s = qt.s_m[tie.good]
        srt = np.argsort(g_along)
        g_along, g_s, g_p = g_along[srt], g_s[srt], prob[tie.good][srt]
        slope = 1.0 if g_along.size < 2 or np.polyfit(g_along, g_s, 1)[0] >= 0 else -1.0
        for k in members[~seen_tree[members]].tolist():
            a = m_along[k]
            s_hint = float(np.interp(a, g_along, g_s))
            if a < g_along[0]:
                s_hint = float(g_s[0] + slope * (a - g_along[0]))
            elif a > g_along[-1]:
                s_hint = float(g_s[-1] + slope * (a - g_along[-1]))
            q_xy = tie.align.inverse_apply(mxy[k][None, :], np.array([s_hint]))
            s_q, off = _project_s(p, q_xy)
            p_empty = _empty_probability(p, float(s_q[0]), cfg.empty_window_m, lo_h, hi_h)
            if p_empty is None:
                continue  # the pass did not reach it
            before = g_p[g_along < a]
            after = g_p[g_along > a]
            flanks = [x[-1] if x is before else x[0] for x in (before, after) if x.size]
            p_passed = float(min(flanks)) if flanks else 0.0
            p_missing = p_passed * (1.0 - best_post[k]) * p_empty
            side_prob.setdefault(int(plant_pos[k]), []).append(p_missing)
    # a side seen in one pass but covered by another is seen: side_prob holds unseen trees only,
    # so a plant with any of its per-side trees recorded is present
    seen_plant = np.zeros(len(plants), dtype=bool)
    seen_plant[plant_pos[seen_tree]] = True
    miss_pos, miss_p = [], []
    for pos, ps in side_prob.items():
        if seen_plant[pos] or plants.status[pos] != PlantStatus.PRESENT.value:
            continue
        pm = float(min(ps))
        if pm >= cfg.change_min_probability:
            miss_pos.append(pos)
            miss_p.append(pm)
    back_pos = np.flatnonzero(seen_plant & (plants.status == PlantStatus.MISSING.value))

    # 4. New trees: observations no plant explains.
    present = plants.present.copy()
    present[np.array(miss_pos, dtype=np.int64)] = False
    standing = present[plant_pos]  # per-side trees whose crowns still stand
    present_xy = np.column_stack([plants.x[present], plants.y[present]])
    present_line = plants.line_id[present]
    present_along = plants.along_m[present]
    kd = cKDTree(present_xy) if present_xy.shape[0] else None
    cand: list[tuple[int, int, float]] = []  # (observation, tie index, p_new)
    for ti, tie in enumerate(ties):
        p = query.passes[tie.k]
        members = side_members(tie.side_key)
        if members.size == 0:
            continue
        line = tie.side_key // 2
        span_lo, span_hi = float(m_lo[members].min()), float(m_hi[members].max())
        crowns = members[standing[members]]
        by_lo = crowns[np.argsort(m_lo[crowns])]
        for o in tie.obs[~recorded[tie.obs]].tolist():
            xy = mapped[o]
            d_near = float(kd.query(xy)[0]) if kd is not None else np.inf
            if d_near <= reach:
                continue
            a = float(lines.along(np.array([line]), xy[:1], xy[1:])[0])
            if not span_lo <= a <= span_hi:
                continue
            # inside a mapped crown of this side?
            j = int(np.searchsorted(m_lo[by_lo], a, side="right"))
            if any(m_lo[t] <= a <= m_hi[t] for t in by_lo[max(j - 2, 0) : j].tolist()):
                continue
            # does its own extent cover a present plant's trunk?
            f = p.features
            s_lo = f.s0_m + qt.slice_start[o] * f.slice_width_m
            s_hi = f.s0_m + qt.slice_stop[o] * f.slice_width_m
            tan = _tangent(p, np.array([qt.s_m[o]]))[0]
            ends = qxy[o] + np.outer([s_lo - qt.s_m[o], s_hi - qt.s_m[o]], tan)
            e_map = tie.align.apply(ends, np.array([s_lo, s_hi]))
            e_along = lines.along(np.array([line, line]), e_map[:, 0], e_map[:, 1])
            on_line = present_line == line
            if np.any(
                on_line & (present_along >= e_along.min()) & (present_along <= e_along.max())
            ):
                continue
            sigma = reach / 3.0
            cand.append((o, ti, float(1.0 - np.exp(-0.5 * (d_near / sigma) ** 2))))

    next_tree = int(mt.tree_id.max(initial=-1)) + 1
    next_plant = int(plants.plant_id.max(initial=-1)) + 1
    new_hist: list[dict[str, float]] = []
    new_plant_rows: list[dict[str, object]] = []
    new_tree_rows: list[dict[str, object]] = []
    new_h_sigs: list[NDArray[np.float64]] = []
    new_v_sigs: list[NDArray[np.float64]] = []
    change_rows: list[tuple[int, str, float, float, float, int]] = []
    if cand:
        c_obs = np.array([c[0] for c in cand], dtype=np.int64)
        c_xy = mapped[c_obs]
        # one plant per physical tree: candidates within reach of each other, different passes
        parent = np.arange(len(cand))
        for a_, b_ in (
            cKDTree(c_xy).query_pairs(reach, output_type="ndarray").tolist()
            if len(cand) > 1
            else []
        ):
            if qt.row_id[c_obs[a_]] == qt.row_id[c_obs[b_]]:
                continue
            ra, rb = a_, b_
            while parent[ra] != ra:
                ra = parent[ra]
            while parent[rb] != rb:
                rb = parent[rb]
            parent[max(ra, rb)] = min(ra, rb)
        roots = np.array([_root(parent, i) for i in range(len(cand))])
        for r in np.unique(roots).tolist():
            grp = np.flatnonzero(roots == r)
            plant_id = next_plant
            next_plant += 1
            pxy = c_xy[grp].mean(axis=0)
            tie0 = ties[cand[grp[0]][1]]
            line = tie0.side_key // 2
            sides_done: dict[int, int] = {}
            for g in grp.tolist():
                ob, ti, p_new = cand[g]
                tie = ties[ti]
                if tie.side_key in sides_done:
                    # the same side seen twice in the survey: one per-side tree, two observations
                    new_hist.append(
                        _hist(
                            plant_id, survey_id, sides_done[tie.side_key], qt, ob, p_new, mapped[ob]
                        )
                    )
                    continue
                tree_id = next_tree
                next_tree += 1
                sides_done[tie.side_key] = tree_id
                row = _insert_row(
                    tie, side_members(tie.side_key), mt, m_along, lines, mapped[ob], line
                )
                h_sig = qt.height_signature[ob]
                v_sig = qt.volume_signature[ob]
                f = query.passes[tie.k].features
                off_lo = f.s0_m + qt.slice_start[ob] * f.slice_width_m - qt.s_m[ob]
                off_hi = f.s0_m + qt.slice_stop[ob] * f.slice_width_m - qt.s_m[ob]
                if tie.reversed:
                    h_sig, v_sig = h_sig[::-1], v_sig[::-1]
                    off_lo, off_hi = -off_hi, -off_lo
                s_new = _s_in_pass(
                    row,
                    mt,
                    m_along,
                    lines.along(np.array([line]), mapped[ob][:1], mapped[ob][1:])[0],
                )
                rs = rows.slices.get(row)
                s0, w = (
                    (rs.s0_m, rs.slice_width_m)
                    if rs is not None
                    else (0.0, tree_map.config.slices.slice_width_m)
                )
                start = int(np.round((s_new + off_lo - s0) / w))
                new_tree_rows.append(
                    {
                        "tree_id": tree_id,
                        "row_id": row,
                        "index": -1,
                        "x": mapped[ob][0],
                        "y": mapped[ob][1],
                        "width": qt.width[ob],
                        "height": qt.height[ob],
                        "volume": qt.volume[ob],
                        "n_points": qt.n_points[ob],
                        "small": qt.small[ob],
                        "time": qt.time[ob],
                        "s_m": s_new,
                        "slice_start": start,
                        "slice_stop": start + int(h_sig.shape[0]),
                        "plant_id": plant_id,
                    }
                )
                new_h_sigs.append(np.asarray(h_sig, dtype=np.float64))
                new_v_sigs.append(np.asarray(v_sig, dtype=np.float64))
                new_hist.append(_hist(plant_id, survey_id, tree_id, qt, ob, p_new, mapped[ob]))
            obs_g = [cand[g][0] for g in grp.tolist()]
            p_new = float(np.mean([cand[g][2] for g in grp.tolist()]))
            new_plant_rows.append(
                {
                    "plant_id": plant_id,
                    "x": pxy[0],
                    "y": pxy[1],
                    "height": float(np.max(qt.height[obs_g])),
                    "width": float(np.max(qt.width[obs_g])),
                    "volume": float(np.max(qt.volume[obs_g])),
                    "n_sides": len({s % 2 for s in sides_done}),
                    "status": PlantStatus.PRESENT.value,
                    "line_id": line,
                    "along_m": float(lines.along(np.array([line]), pxy[:1], pxy[1:])[0]),
                }
            )
            change_rows.append(
                (
                    plant_id,
                    ChangeStatus.NEW,
                    float(pxy[0]),
                    float(pxy[1]),
                    p_new,
                    len({s % 2 for s in sides_done}),
                )
            )

    # The new per-side trees' places in their passes (ids never change; the order does).
    new_trees = _new_tree_table(new_tree_rows, new_h_sigs, new_v_sigs)
    row_orders: dict[int, NDArray[np.int64]] = {}
    index = new_trees.index.copy()
    for row in np.unique(new_trees.row_id).tolist():
        old = np.flatnonzero(mt.row_id == row)
        old = old[np.argsort(mt.index[old], kind="stable")]
        new = np.flatnonzero(new_trees.row_id == row)
        ids = np.concatenate([mt.tree_id[old], new_trees.tree_id[new]])
        # keep the old order; put each new tree where its s falls among them
        old_s = mt.s_m[old]
        increasing = old_s.size < 2 or old_s[-1] >= old_s[0]
        key = np.concatenate(
            [
                np.arange(old.size, dtype=np.float64),
                _insertion_keys(old_s, new_trees.s_m[new], increasing),
            ]
        )
        # new trees in one gap go in scanning order
        s_dir = np.concatenate([old_s, new_trees.s_m[new]]) * (1.0 if increasing else -1.0)
        order = np.lexsort((s_dir, key))
        row_orders[int(row)] = ids[order]
        pos_of = np.empty(order.size, np.int64)
        pos_of[order] = np.arange(order.size)
        index[new] = pos_of[old.size :]
    new_trees = TreeTable.from_columns(
        {
            **{c: new_trees.column(c) for c in TREE_COLUMNS if c != "index"},
            "index": index,
            "plant_id": new_trees.plant_id,
        },
        new_trees.height_signature,
        new_trees.volume_signature,
    )

    # History of the matched observations.
    o = hist_obs
    k = hist_tree[o]
    matched = HistoryTable.from_columns(
        {
            "plant_id": mt.plant_id[k],
            "survey_id": np.full(o.size, survey_id),
            "tree_id": mt.tree_id[k],
            "time": qt.time[o],
            "height": qt.height[o],
            "width": qt.width[o],
            "volume": qt.volume[o],
            "probability": hist_prob[o],
            "x": mapped[o, 0],
            "y": mapped[o, 1],
        }
    )
    history = HistoryTable.concatenate([matched, _hist_table(new_hist)])
    for pos, pm in zip(miss_pos, miss_p, strict=True):
        change_rows.append(
            (
                int(plants.plant_id[pos]),
                ChangeStatus.MISSING,
                float(plants.x[pos]),
                float(plants.y[pos]),
                pm,
                0,
            )
        )
    change_rows.sort(key=lambda r: (r[1] != ChangeStatus.MISSING, r[0]))
    changes = Changes(
        plant_id=np.array([r[0] for r in change_rows], dtype=np.int64),
        status=np.array([r[1] for r in change_rows], dtype="<U7"),
        x=np.array([r[2] for r in change_rows], dtype=np.float64),
        y=np.array([r[3] for r in change_rows], dtype=np.float64),
        probability=np.array([r[4] for r in change_rows], dtype=np.float64),
        survey_id=np.full(len(change_rows), survey_id, dtype=np.int64),
        n_sides=np.array([r[5] for r in change_rows], dtype=np.int64),
    )
    status_id = np.concatenate(
        [plants.plant_id[np.array(miss_pos, dtype=np.int64)], plants.plant_id[back_pos]]
    )
    status_val = np.array(
        [PlantStatus.MISSING.value] * len(miss_pos) + [PlantStatus.PRESENT.value] * back_pos.size,
        dtype="<U7",
    )
    t_query = query.survey.gps_time
    return InventoryUpdate(
        survey_id=int(survey_id),
        history=history,
        new_plants=PlantTable.from_columns(
            {c: np.array([r[c] for r in new_plant_rows]) for c in PlantTable.__dataclass_fields__}
        )
        if new_plant_rows
        else PlantTable.empty(),
        new_trees=new_trees,
        row_orders=row_orders,
        status_plant_id=status_id.astype(np.int64),
        status_value=status_val,
        changes=changes,
        n_observed=int(qt.tree_id.shape[0]),
        n_localised_passes=len(ties),
        n_passes=len(query.passes),
        time_start=float(t_query.min()) if t_query.size else float("nan"),
        time_end=float(t_query.max()) if t_query.size else float("nan"),
    )


def _same_tree(
    tree_map: TreeMap, qt: TreeTable, o: int, k: int, reversed_: bool, cfg: InventoryConfig
) -> bool:
    """Whether observation ``o`` is map tree ``k`` itself (by its signature and height)."""
    from treeloc.signatures import signature_difference

    obs = qt.height_signature[o]
    obs = obs[::-1] if reversed_ else obs
    sig = tree_map.trees.height_signature[k]
    lik = tree_map.likelihood
    like = float(
        lik.of_raw(np.array([signature_difference(obs, sig)]), int(obs.size), np.array([sig.size]))[
            0
        ]
    )
    tall = qt.height[o] >= cfg.reappear_min_height_ratio * tree_map.trees.height[k]
    return like >= cfg.reappear_min_likelihood and bool(tall)


def _root(parent: NDArray[np.int64], i: int) -> int:
    while parent[i] != i:
        i = int(parent[i])
    return i


def _hist(
    plant_id: int,
    survey_id: int,
    tree_id: int,
    qt: TreeTable,
    o: int,
    p: float,
    xy: NDArray[np.float64],
) -> dict[str, float]:
    return {
        "plant_id": plant_id,
        "survey_id": survey_id,
        "tree_id": tree_id,
        "time": float(qt.time[o]),
        "height": float(qt.height[o]),
        "width": float(qt.width[o]),
        "volume": float(qt.volume[o]),
        "probability": p,
        "x": float(xy[0]),
        "y": float(xy[1]),
    }


def _hist_table(rows: list[dict[str, float]]) -> HistoryTable:
    if not rows:
        return HistoryTable.empty()
    return HistoryTable.from_columns({c: np.array([r[c] for r in rows]) for c in rows[0]})


def _insert_row(
    tie: _PassTie,
    members: NDArray[np.int64],
    mt: TreeTable,
    m_along: NDArray[np.float64],
    lines: object,
    xy: NDArray[np.float64],
    line: int,
) -> int:
    """The map pass of a side whose stretch holds along-line position of ``xy`` (or the nearest)."""
    a = float(lines.along(np.array([line]), xy[:1], xy[1:])[0])  # type: ignore[attr-defined]
    best, best_d = int(mt.row_id[members[0]]), np.inf
    for row in np.unique(mt.row_id[members]).tolist():
        sel = members[mt.row_id[members] == row]
        lo, hi = float(m_along[sel].min()), float(m_along[sel].max())
        d = 0.0 if lo <= a <= hi else min(abs(a - lo), abs(a - hi))
        if d < best_d:
            best, best_d = int(row), d
    return best


def _s_in_pass(row: int, mt: TreeTable, m_along: NDArray[np.float64], a: float) -> float:
    """Along-pass position in map pass ``row`` of along-line position ``a`` (interpolated)."""
    sel = np.flatnonzero(mt.row_id == row)
    al, s = m_along[sel], mt.s_m[sel]
    order = np.argsort(al)
    al, s = al[order], s[order]
    if al.size == 1:
        return float(s[0] + (a - al[0]))
    slope = 1.0 if np.polyfit(al, s, 1)[0] >= 0 else -1.0
    if a < al[0]:
        return float(s[0] + slope * (a - al[0]))
    if a > al[-1]:
        return float(s[-1] + slope * (a - al[-1]))
    return float(np.interp(a, al, s))


def _insertion_keys(
    old_s: NDArray[np.float64], new_s: NDArray[np.float64], increasing: bool
) -> NDArray[np.float64]:
    """Fractional positions among the old trees (0..M-1) where new trees at new_s (K,) go."""
    s = old_s if increasing else -old_s
    q = new_s if increasing else -new_s
    # after every old tree with s below it: count - 0.5 keeps it between them
    return np.array([np.sum(s < v) - 0.5 for v in q], dtype=np.float64)


def _new_tree_table(
    rows: list[dict[str, object]], h: list[NDArray[np.float64]], v: list[NDArray[np.float64]]
) -> TreeTable:
    data = {c: np.array([r[c] for r in rows]) if rows else np.empty(0) for c in TREE_COLUMNS}
    plant = (
        np.array([r["plant_id"] for r in rows], dtype=np.int64) if rows else np.empty(0, np.int64)
    )
    return TreeTable.from_columns(
        {**data, "plant_id": plant}, Signatures.from_list(h), Signatures.from_list(v)
    )
