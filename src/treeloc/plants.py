"""Plants: one record per physical tree, from the per-side trees of a map (ours).

A line of trees scanned from the alleys on both of its sides appears twice in the map, once per
row pass: each side is its own sequence of localisation states (paper 3.3). The inventory
needs one record per physical tree, a *plant*. The per-side trees are associated in four steps:

1. Lines, from geometry only. Two passes see the same line when their trunk estimates coincide:
   a KD-tree over every trunk gives the pairs within ``plant_reach_m`` of trees of different,
   parallel passes (headings equal modulo pi); a pass pair whose coinciding trunks make at least
   ``line_min_overlap`` of the shorter pass is linked, and linked passes form one line. A line
   gets an axis (its passes' mean heading modulo pi, through its trunks) and each pass a side
   of it, +1 or -1, from where its vehicle path lies.
2. Plants within a line: the candidate pairs, nearest first, join clusters greedily, a cluster
   holding at most one tree per pass and two clusters joining only while their mean trunks stay
   within reach (a numba kernel; with the KD-tree the whole association is O(N log N)).
3. Merged crowns: a tree left alone whose along-line extent covers the trunk of a plant seen
   from another pass is that plant seen together with a neighbour (its side merged two crowns
   into one segment): it joins the nearest such plant instead of becoming a false plant (its
   trunk estimate is not used). When that plant is a lone tree whose extent covers this one's
   trunk too, the two are one tree whose trunk estimates disagree: both are used.
4. A plant sits at the mean trunk of its trees (the lateral biases of the two sides, each seeing
   the near face of the trunk, cancel); its height, width and volume are the largest of its
   sides' (each side sees the crown partly occluded); ``n_sides`` counts the distinct sides of
   its line it was seen from. Plant ids follow (line, position along the line).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from enum import StrEnum
from typing import TYPE_CHECKING, Any

import numba
import numpy as np
from numpy.typing import NDArray

from treeloc.config import InventoryConfig

if TYPE_CHECKING:
    from treeloc.treemap import RowTable, TreeTable

__all__ = [
    "LINE_COLUMNS",
    "PLANT_COLUMNS",
    "LineTable",
    "PlantAssociation",
    "PlantStatus",
    "PlantTable",
    "associate_plants",
    "pairs_within",
    "side_tree_extents",
]


class PlantStatus(StrEnum):
    """What the latest survey that passed a plant says of it."""

    PRESENT = "present"
    MISSING = "missing"


#: the columns of a :class:`PlantTable`, in file order
PLANT_COLUMNS = (
    "plant_id",
    "x",
    "y",
    "height",
    "width",
    "volume",
    "n_sides",
    "status",
    "line_id",
    "along_m",
)
#: the columns of a :class:`LineTable`
LINE_COLUMNS = ("line_id", "x0", "y0", "x1", "y1")
_PLANT_INT = frozenset({"plant_id", "n_sides", "line_id"})
_STATUS_DTYPE = "<U7"


@dataclass(frozen=True)
class PlantTable:
    """Plants, columnar (P,) each, in ``plant_id`` order.

    ``x, y`` the trunk in the map's frame (m); ``height`` (m), ``width`` (along-row extent, m),
    ``volume`` (m^3); ``n_sides`` 1 or 2; ``status`` a :class:`PlantStatus` value; ``line_id``
    the line of trees it stands in and ``along_m`` its position along that line's axis.
    """

    plant_id: NDArray[np.int64]
    x: NDArray[np.float64]
    y: NDArray[np.float64]
    height: NDArray[np.float64]
    width: NDArray[np.float64]
    volume: NDArray[np.float64]
    n_sides: NDArray[np.int64]
    status: NDArray[np.str_]
    line_id: NDArray[np.int64]
    along_m: NDArray[np.float64]

    def __len__(self) -> int:
        return int(self.plant_id.shape[0])

    def column(self, name: str) -> NDArray[np.generic]:
        """One column by name (one of :data:`PLANT_COLUMNS`)."""
        if name not in PLANT_COLUMNS:
            raise KeyError(name)
        return np.asarray(getattr(self, name))

    @classmethod
    def from_columns(cls, columns: Mapping[str, NDArray[np.generic]]) -> PlantTable:
        """Build from every column of :data:`PLANT_COLUMNS`; an unknown status is a ValueError."""
        cols: dict[str, NDArray[np.generic]] = {}
        for c in PLANT_COLUMNS:
            a = np.asarray(columns[c])
            if c == "status":
                a = a.astype(_STATUS_DTYPE)
                bad = set(np.unique(a).tolist()) - {s.value for s in PlantStatus}
                if bad:
                    raise ValueError(f"unknown plant status {sorted(bad)[0]!r}")
            else:
                a = a.astype(np.int64 if c in _PLANT_INT else np.float64)
            cols[c] = a
        return cls(**cols)  # type: ignore[arg-type]

    @classmethod
    def empty(cls) -> PlantTable:
        return cls.from_columns({c: np.empty(0) for c in PLANT_COLUMNS})

    @property
    def present(self) -> NDArray[np.bool_]:
        """(P,) the plant's status is present."""
        return self.status == PlantStatus.PRESENT.value

    def index_of(self, plant_id: NDArray[np.int64]) -> NDArray[np.int64]:
        """Positions in this table of the given plant ids (each must exist)."""
        order = np.argsort(self.plant_id, kind="stable")
        pos = np.searchsorted(self.plant_id[order], plant_id)
        pos = np.clip(pos, 0, max(len(self) - 1, 0))
        found = order[pos] if len(self) else pos
        if len(self) == 0 or np.any(self.plant_id[found] != plant_id):
            raise KeyError("unknown plant id")
        return found.astype(np.int64)


@dataclass(frozen=True)
class LineTable:
    """Lines of trees (L,): ``along_m`` is measured from ``(x0, y0)`` towards ``(x1, y1)``."""

    line_id: NDArray[np.int64]
    x0: NDArray[np.float64]
    y0: NDArray[np.float64]
    x1: NDArray[np.float64]
    y1: NDArray[np.float64]

    def __len__(self) -> int:
        return int(self.line_id.shape[0])

    @classmethod
    def from_columns(cls, columns: Mapping[str, NDArray[np.generic] | list[float]]) -> LineTable:
        cols: dict[str, Any] = {
            c: np.asarray(columns[c]).astype(np.int64 if c == "line_id" else np.float64)
            for c in LINE_COLUMNS
        }
        return cls(**cols)

    @classmethod
    def empty(cls) -> LineTable:
        return cls.from_columns({c: np.empty(0) for c in LINE_COLUMNS})

    def column(self, name: str) -> NDArray[np.generic]:
        if name not in LINE_COLUMNS:
            raise KeyError(name)
        return np.asarray(getattr(self, name))

    def axes(self, line_id: NDArray[np.int64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Origins (K, 2) and unit directions (K, 2) of the lines ``line_id`` (K,)."""
        k = np.searchsorted(self.line_id, line_id)
        origin = np.column_stack([self.x0[k], self.y0[k]])
        d = np.column_stack([self.x1[k] - self.x0[k], self.y1[k] - self.y0[k]])
        norm = np.hypot(d[:, 0], d[:, 1])
        d = np.where(norm[:, None] > 0, d / np.maximum(norm, 1e-12)[:, None], [[1.0, 0.0]])
        return origin, d

    def along(
        self, line_id: NDArray[np.int64], x: NDArray[np.float64], y: NDArray[np.float64]
    ) -> NDArray[np.float64]:
        """(K,) positions along the lines' axes of points (x, y) (K,) in the map frame (m)."""
        origin, d = self.axes(np.asarray(line_id, dtype=np.int64))
        return (np.asarray(x) - origin[:, 0]) * d[:, 0] + (np.asarray(y) - origin[:, 1]) * d[:, 1]


@dataclass(frozen=True)
class PlantAssociation:
    """The plants of a map's per-side trees.

    Attributes
    ----------
    plants : PlantTable
        P plants, every one ``present``.
    lines : LineTable
    plant_of_tree : (N,) int64
        The plant id of each per-side tree (in the trees' order).
    line_of_row, side_of_row : (R,) int64
        Per row pass (in the rows' order): its line, and the side of the line's axis its vehicle
        path lies on (+1 left of the axis direction, -1 right).
    """

    plants: PlantTable
    lines: LineTable
    plant_of_tree: NDArray[np.int64]
    line_of_row: NDArray[np.int64]
    side_of_row: NDArray[np.int64]


def _find(parent: NDArray[np.int64], i: int) -> int:
    root = i
    while parent[root] != root:
        root = parent[root]
    while parent[i] != root:
        parent[i], i = root, parent[i]
    return root


_find_nb = numba.njit(cache=True)(_find)


@numba.njit(cache=True)
def _greedy_clusters(pi, pj, order, pass_of, x, y, reach):  # type: ignore[no-untyped-def]
    # Clusters as union-find roots; each root heads a linked list of its members (nxt, tail).
    n = x.size
    parent = np.arange(n)
    nxt = np.full(n, -1, np.int64)
    tail = np.arange(n)
    sx = x.copy()
    sy = y.copy()
    cnt = np.ones(n)
    r2 = reach * reach
    for k in order:
        a = _find_nb(parent, pi[k])
        b = _find_nb(parent, pj[k])
        if a == b:
            continue
        dx = sx[a] / cnt[a] - sx[b] / cnt[b]
        dy = sy[a] / cnt[a] - sy[b] / cnt[b]
        if dx * dx + dy * dy > r2:
            continue
        conflict = False
        m = a
        while m != -1 and not conflict:
            q = b
            while q != -1:
                if pass_of[m] == pass_of[q]:
                    conflict = True
                    break
                q = nxt[q]
            m = nxt[m]
        if conflict:
            continue
        parent[b] = a
        nxt[tail[a]] = b
        tail[a] = tail[b]
        sx[a] += sx[b]
        sy[a] += sy[b]
        cnt[a] += cnt[b]
    out = np.empty(n, np.int64)
    for i in range(n):
        out[i] = _find_nb(parent, i)
    return out


def _path_points(rows: RowTable, k: int, s: NDArray[np.float64]) -> NDArray[np.float64] | None:
    """Points (K, 2) of pass k's path at arc lengths s (K,), or None without a stored path."""
    if k >= len(rows.paths) or len(rows.paths[k]) < 2:
        return None
    p = rows.paths[k]
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(p, axis=0).T))])
    return np.column_stack([np.interp(s, arc, p[:, 0]), np.interp(s, arc, p[:, 1])])


def side_tree_extents(
    trees: TreeTable, rows: RowTable, lines: LineTable, line_of_row: NDArray[np.int64]
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Per-side trees' trunks and extents along their lines' axes.

    Returns
    -------
    along, lo, hi : (N,) float64
        Trunk position and the segment's along-row extent [lo, hi] on the line's axis (m).
    """
    pos = np.searchsorted(rows.row_id, trees.row_id)
    line = line_of_row[pos]
    along = lines.along(line, trees.x, trees.y)
    _, d = lines.axes(line)
    heading = rows.heading[pos]
    travel = rows.gear[pos][:, None] * np.column_stack([np.cos(heading), np.sin(heading)])
    sign = np.where((travel * d).sum(axis=1) >= 0, 1.0, -1.0)
    s0 = np.array(
        [rows.slices[r].s0_m if r in rows.slices else np.nan for r in trees.row_id.tolist()]
    )
    w = np.array(
        [
            rows.slices[r].slice_width_m if r in rows.slices else np.nan
            for r in trees.row_id.tolist()
        ]
    )
    s_lo = s0 + trees.slice_start * w - trees.s_m
    s_hi = s0 + trees.slice_stop * w - trees.s_m
    fallback = ~np.isfinite(s_lo) | ~np.isfinite(s_hi)
    s_lo = np.where(fallback, -0.5 * trees.width, s_lo)
    s_hi = np.where(fallback, 0.5 * trees.width, s_hi)
    a, b = along + sign * s_lo, along + sign * s_hi
    return along, np.minimum(a, b), np.maximum(a, b)


#: the cells of a grid of edge ``r`` whose points may lie within ``r`` of a point of cell
#: ``(0, 0)``, half of them (the other half's pairs are those cells' own)
_HALF_NEIGHBOURHOOD = ((0, 0), (0, 1), (1, -1), (1, 0), (1, 1))


def pairs_within(xy: NDArray[np.float64], r: float) -> NDArray[np.int64]:
    """Every pair of points at most ``r`` apart, ``(K, 2)`` indices ``i < j`` in lexicographic
    order: the pairs of ``scipy.spatial.cKDTree(xy).query_pairs(r)``, by a grid of ``r`` cells
    (each point against its own cell and four neighbours'), in O(N + K) and without scipy's
    spatial module (whose import is a tenth of a second of every ``treeloc map``)."""
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    n = xy.shape[0]
    if not (np.isfinite(r) and r > 0):
        raise ValueError(f"the reach must be a positive distance, not {r}")
    if not np.all(np.isfinite(xy)):
        raise ValueError("the points must be finite")
    if n < 2:
        return np.empty((0, 2), np.int64)
    low = xy.min(axis=0)
    # cells a little wider than r: two points within r are never two cells apart, whatever
    # the rounding of their cell coordinates; wider still where the points spread over more
    # than 2^30 cells an axis (the cell keys stay within int64)
    edge = max(r * (1.0 + 1e-6), float((xy.max(axis=0) - low).max()) / 2**30)
    cell = np.floor((xy - low) / edge).astype(np.int64)
    stride = int(cell[:, 1].max()) + 3  # column +-1 stays within a row of the key
    key = cell[:, 0] * stride + cell[:, 1] + 1
    order = np.argsort(key, kind="stable")
    sorted_key = key[order]
    found_i, found_j = [], []
    for di, dj in _HALF_NEIGHBOURHOOD:
        lo = np.searchsorted(sorted_key, sorted_key + di * stride + dj, side="left")
        hi = np.searchsorted(sorted_key, sorted_key + di * stride + dj, side="right")
        if di == 0 and dj == 0:
            lo = np.maximum(lo, np.arange(n) + 1)  # own cell: the points after this one
        count = np.maximum(hi - lo, 0)
        a = np.repeat(np.arange(n), count)
        b = np.repeat(lo - np.cumsum(count) + count, count) + np.arange(int(count.sum()))
        found_i.append(order[a])
        found_j.append(order[b])
    i, j = np.concatenate(found_i), np.concatenate(found_j)
    d = xy[i] - xy[j]
    near = d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] <= r * r
    i, j = i[near], j[near]
    pairs = np.column_stack([np.minimum(i, j), np.maximum(i, j)])
    return pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]


def associate_plants(
    trees: TreeTable, rows: RowTable, cfg: InventoryConfig | None = None, first_plant_id: int = 0
) -> PlantAssociation:
    """The plants of a map's per-side trees (module docstring).

    Parameters
    ----------
    trees : TreeTable
        N per-side trees in the map's frame, each in a pass of ``rows``.
    rows : RowTable
        The row passes (headings, gears, paths, slice grids).
    cfg : InventoryConfig
    first_plant_id : int
        Id of the first plant.

    Returns
    -------
    PlantAssociation
    """
    cfg = cfg or InventoryConfig()
    n = len(trees)
    n_rows = len(rows)
    row_pos = np.searchsorted(rows.row_id, trees.row_id).astype(np.int64)
    if n and (
        np.any(row_pos >= n_rows)
        or np.any(rows.row_id[np.minimum(row_pos, n_rows - 1)] != trees.row_id)
    ):
        raise ValueError("every tree must be in a pass of rows")
    xy = np.column_stack([trees.x, trees.y])
    heading = rows.heading[row_pos] if n else np.zeros(0)

    # 1. Candidate pairs: trunks within reach, of different parallel passes.
    pairs = pairs_within(xy, cfg.plant_reach_m)
    i, j = pairs[:, 0], pairs[:, 1]
    keep = (row_pos[i] != row_pos[j]) & (
        np.abs(np.sin(heading[i] - heading[j])) <= np.sin(cfg.parallel_tolerance_rad)
    )
    i, j = i[keep], j[keep]

    # Lines: passes linked by enough coinciding trunks (of the shorter pass).
    per_row = np.bincount(row_pos, minlength=n_rows)
    a, b = np.minimum(row_pos[i], row_pos[j]), np.maximum(row_pos[i], row_pos[j])
    key = a * max(n_rows, 1) + b
    uniq, counts = np.unique(key, return_counts=True)
    ra, rb = uniq // max(n_rows, 1), uniq % max(n_rows, 1)
    linked = counts >= np.maximum(1.0, cfg.line_min_overlap * np.minimum(per_row[ra], per_row[rb]))
    parent = np.arange(n_rows, dtype=np.int64)
    for p, q in zip(ra[linked].tolist(), rb[linked].tolist(), strict=True):
        rp, rq = _find(parent, p), _find(parent, q)
        if rp != rq:
            parent[max(rp, rq)] = min(rp, rq)
    group = np.array([_find(parent, k) for k in range(n_rows)], dtype=np.int64)
    _, line_of_row = np.unique(group, return_inverse=True)
    line_of_row = line_of_row.astype(np.int64)
    n_lines = int(line_of_row.max(initial=-1)) + 1

    # Line axes: mean heading modulo pi (doubled angles), through the trunks.
    tree_line = line_of_row[row_pos] if n else np.zeros(0, np.int64)
    w2 = np.bincount(tree_line, weights=np.cos(2 * heading), minlength=n_lines)
    s2 = np.bincount(tree_line, weights=np.sin(2 * heading), minlength=n_lines)
    row_dir = 0.5 * np.arctan2(
        np.bincount(line_of_row, weights=np.sin(2 * rows.heading), minlength=n_lines),
        np.bincount(line_of_row, weights=np.cos(2 * rows.heading), minlength=n_lines),
    )
    angle = np.where((w2 != 0) | (s2 != 0), 0.5 * np.arctan2(s2, w2), row_dir)
    d = np.column_stack([np.cos(angle), np.sin(angle)])
    cnt = np.maximum(np.bincount(tree_line, minlength=n_lines), 1)
    cx = np.bincount(tree_line, weights=trees.x, minlength=n_lines) / cnt
    cy = np.bincount(tree_line, weights=trees.y, minlength=n_lines) / cnt
    t = (trees.x - cx[tree_line]) * d[tree_line, 0] + (trees.y - cy[tree_line]) * d[tree_line, 1]
    t_min = np.full(n_lines, np.inf)
    t_max = np.full(n_lines, -np.inf)
    np.minimum.at(t_min, tree_line, t)
    np.maximum.at(t_max, tree_line, t)
    t_min = np.where(np.isfinite(t_min), t_min, 0.0)
    t_max = np.where(np.isfinite(t_max), t_max, 0.0)
    lines = LineTable.from_columns(
        {
            "line_id": np.arange(n_lines),
            "x0": cx + d[:, 0] * t_min,
            "y0": cy + d[:, 1] * t_min,
            "x1": cx + d[:, 0] * np.maximum(t_max, t_min + 1.0),
            "y1": cy + d[:, 1] * np.maximum(t_max, t_min + 1.0),
        }
    )

    # Side of each pass: where its vehicle path lies relative to its trees, across the axis.
    side_of_row = np.ones(n_rows, dtype=np.int64)
    by_row = np.argsort(row_pos, kind="stable")
    row_bounds = np.searchsorted(row_pos[by_row], np.arange(n_rows + 1))
    for k in range(n_rows):
        sel = by_row[row_bounds[k] : row_bounds[k + 1]]
        if sel.size == 0:
            continue
        dk = d[line_of_row[k]]
        vehicle = _path_points(rows, k, trees.s_m[sel])
        if vehicle is None:
            vehicle = np.array([[0.5 * (rows.x0[k] + rows.x1[k]), 0.5 * (rows.y0[k] + rows.y1[k])]])
        v = vehicle - xy[sel]
        cross = dk[0] * v[:, 1] - dk[1] * v[:, 0]
        side_of_row[k] = 1 if float(np.median(cross)) >= 0 else -1

    # 2. Greedy clusters, nearest pairs first, within a line.
    same_line = tree_line[i] == tree_line[j]
    i, j = i[same_line], j[same_line]
    dist = np.hypot(xy[i, 0] - xy[j, 0], xy[i, 1] - xy[j, 1])
    order = np.argsort(dist, kind="stable").astype(np.int64)
    root = (
        _greedy_clusters(
            i,
            j,
            order,
            row_pos,
            trees.x.astype(np.float64),
            trees.y.astype(np.float64),
            float(cfg.plant_reach_m),
        )
        if n
        else np.zeros(0, np.int64)
    )
    _, cluster = np.unique(root, return_inverse=True)
    cluster = cluster.astype(np.int64)
    n_cl = int(cluster.max(initial=-1)) + 1
    primary = np.ones(n, dtype=bool)

    # 3. Merged crowns: a lone tree whose extent covers another pass's plant joins that plant.
    along, lo, hi = side_tree_extents(trees, rows, lines, line_of_row) if n else (np.zeros(0),) * 3
    size = np.bincount(cluster, minlength=n_cl)
    cl_along = np.bincount(cluster, weights=along, minlength=n_cl) / np.maximum(size, 1)
    cl_line = np.zeros(n_cl, np.int64)
    cl_line[cluster] = tree_line
    passes_in_line = np.bincount(line_of_row, minlength=n_lines)
    lone = np.flatnonzero((size[cluster] == 1) & (passes_in_line[tree_line] > 1))
    if lone.size:
        cl_order = np.lexsort((cl_along, cl_line))
        keys_line, keys_along = cl_line[cl_order], cl_along[cl_order]
        by_cluster = np.argsort(cluster, kind="stable")
        cl_bounds = np.searchsorted(cluster[by_cluster], np.arange(n_cl + 1))
        members: dict[int, set[int]] = {}
        gone: set[int] = set()
        received: set[int] = set()
        for u in lone.tolist():
            if int(cluster[u]) in received:
                continue
            ln = tree_line[u]
            a0 = np.searchsorted(keys_line, ln, side="left")
            a1 = np.searchsorted(keys_line, ln, side="right")
            k0 = a0 + np.searchsorted(keys_along[a0:a1], lo[u], side="left")
            k1 = a0 + np.searchsorted(keys_along[a0:a1], hi[u], side="right")
            best, best_d = -1, np.inf
            for c in cl_order[k0:k1].tolist():
                if c == cluster[u] or c in gone:
                    continue
                if c not in members:
                    members[c] = set(row_pos[by_cluster[cl_bounds[c] : cl_bounds[c + 1]]].tolist())
                if row_pos[u] in members[c]:
                    continue
                dd = abs(cl_along[c] - along[u])
                if dd < best_d:
                    best, best_d = c, dd
            if best >= 0:
                # a lone tree of the other side whose extent holds u's trunk as well: one tree
                # whose two trunk estimates disagree (both count), not a merged crown
                mates = by_cluster[cl_bounds[best] : cl_bounds[best + 1]]
                mutual = (
                    mates.size == 1
                    and best not in received
                    and lo[mates[0]] <= along[u] <= hi[mates[0]]
                )
                gone.add(int(cluster[u]))
                received.add(best)
                cluster[u] = best
                primary[u] = bool(mutual)
                members.setdefault(best, set()).add(int(row_pos[u]))
        _, cluster = np.unique(cluster, return_inverse=True)
        cluster = cluster.astype(np.int64)
        n_cl = int(cluster.max(initial=-1)) + 1

    # 4. Plant attributes; ids in (line, along) order.
    wp = primary.astype(np.float64)
    cntp = np.bincount(cluster, weights=wp, minlength=n_cl)
    px = np.bincount(cluster, weights=wp * trees.x, minlength=n_cl) / np.maximum(cntp, 1e-12)
    py = np.bincount(cluster, weights=wp * trees.y, minlength=n_cl) / np.maximum(cntp, 1e-12)
    p_line = np.zeros(n_cl, np.int64)
    p_line[cluster] = tree_line

    def largest(v: NDArray[np.float64]) -> NDArray[np.float64]:
        out = np.full(n_cl, -np.inf)
        np.maximum.at(out, cluster[primary], v[primary])
        return out

    side_key = np.unique(cluster * 2 + (side_of_row[row_pos] > 0))
    n_sides = np.bincount(side_key // 2, minlength=n_cl)
    p_along = lines.along(p_line, px, py)
    rank = np.lexsort((p_along, p_line))
    new_id = np.empty(n_cl, np.int64)
    new_id[rank] = first_plant_id + np.arange(n_cl)
    plants = PlantTable.from_columns(
        {
            "plant_id": new_id[rank],
            "x": px[rank],
            "y": py[rank],
            "height": largest(trees.height)[rank],
            "width": largest(trees.width)[rank],
            "volume": largest(trees.volume)[rank],
            "n_sides": n_sides[rank],
            "status": np.full(n_cl, PlantStatus.PRESENT.value),
            "line_id": p_line[rank],
            "along_m": p_along[rank],
        }
    )
    return PlantAssociation(plants, lines, new_id[cluster], line_of_row, side_of_row)
