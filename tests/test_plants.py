"""Plants from per-side trees: sides of a line found from geometry, one plant per physical tree,
merged crowns attached, ids in (line, along) order; an oracle for the greedy clustering."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from treeloc.config import InventoryConfig
from treeloc.plants import PlantStatus, _greedy_clusters, associate_plants, pairs_within
from treeloc.signatures import Signatures
from treeloc.treemap import ROW_COLUMNS, TREE_COLUMNS, RowSlices, RowTable, TreeTable

SPACING = 5.5
LINE_GAP = 7.0
OFFSET = 3.5  # vehicle path to trunk line


def synthetic(
    n_lines: int = 3,
    n_pos: int = 30,
    sides: tuple[tuple[int, int], ...] = ((0, -1), (1, 1), (1, -1), (2, 1)),
    noise: float = 0.15,
    seed: int = 0,
    bearing: float = 0.7,
    drop: dict[int, set[int]] | None = None,
) -> tuple[TreeTable, RowTable, np.ndarray, np.ndarray]:
    """Trees on ``n_lines`` lines seen by passes ``sides`` = (line, side): side +1 drives the
    alley above the line facing -u, -1 the alley below facing +u. Returns the trees, the rows,
    the true position (line * n_pos + index) of each tree and the true side of each pass."""
    rng = np.random.default_rng(seed)
    rot = np.array([[np.cos(bearing), -np.sin(bearing)], [np.sin(bearing), np.cos(bearing)]])
    origin = np.array([6.1e5, 6.1e6])
    cols: dict[str, list] = {k: [] for k in TREE_COLUMNS}
    truth, heights = [], []
    row_cols: dict[str, list] = {k: [] for k in ROW_COLUMNS}
    paths, slices = [], {}
    u_true = {
        (ln, k): k * SPACING + rng.normal(0, 0.2) for ln in range(n_lines) for k in range(n_pos)
    }
    tid = 0
    for r, (ln, side) in enumerate(sides):
        facing = -1 if side > 0 else 1
        u0, u1 = -6.0, n_pos * SPACING + 6.0
        us = np.linspace(u0, u1, 200)[::facing]
        v_path = ln * LINE_GAP + side * OFFSET
        path = np.column_stack([us, np.full(us.size, v_path)]) @ rot.T + origin
        s_path = np.abs(us - us[0])
        heading = float(np.arctan2(*(rot @ [facing, 0.0])[::-1]))
        ks = [k for k in range(n_pos) if k not in (drop or {}).get(r, set())]
        ks = ks if facing > 0 else ks[::-1]
        for idx, k in enumerate(ks):
            u = u_true[(ln, k)] + rng.normal(0, noise)
            v = ln * LINE_GAP + side * 0.12 + rng.normal(0, noise)  # each side sees the near face
            xy = rot @ [u, v] + origin
            s = abs(u - us[0])
            w = 4.6
            for key, val in (
                ("tree_id", tid),
                ("row_id", r),
                ("index", idx),
                ("x", xy[0]),
                ("y", xy[1]),
                ("width", w),
                ("height", 5.0 + 0.01 * k),
                ("volume", 10.0),
                ("n_points", 100),
                ("small", False),
                ("time", 100.0 * r + s),
                ("s_m", s),
                ("slice_start", int((s - w / 2) / 0.2)),
                ("slice_stop", int((s + w / 2) / 0.2)),
            ):
                cols[key].append(val)
            truth.append(ln * n_pos + k)
            heights.append(np.full(23, 5.0))
            tid += 1
        paths.append(path)
        slices[r] = RowSlices(0.0, 0.2, np.zeros(10), np.zeros(10))
        for key, val in (
            ("row_id", r),
            ("t_start", 100.0 * r),
            ("t_end", 100.0 * r + 90),
            ("heading", heading),
            ("gear", 1),
            ("line_offset_m", OFFSET),
            ("n_trees", len(ks)),
            ("x0", path[0, 0]),
            ("y0", path[0, 1]),
            ("x1", path[-1, 0]),
            ("y1", path[-1, 1]),
            ("length_m", s_path[-1]),
        ):
            row_cols[key].append(val)
    sig = Signatures.from_list(heights)
    trees = TreeTable.from_columns({k: np.array(v) for k, v in cols.items()}, sig, sig)
    rows = RowTable.from_columns(
        {k: np.array(v) for k, v in row_cols.items()}, tuple(paths), slices
    )
    return trees, rows, np.array(truth), np.array([s for _, s in sides])


def _partition(labels: np.ndarray) -> set[frozenset[int]]:
    return {frozenset(np.flatnonzero(labels == v).tolist()) for v in np.unique(labels)}


def test_two_sided_lines_give_one_plant_per_tree() -> None:
    trees, rows, truth, sides = synthetic()
    a = associate_plants(trees, rows)
    assert _partition(a.plant_of_tree) == _partition(truth)
    # passes 1 and 2 see line 1 from both sides; 0 and 3 are alone on their lines
    assert a.line_of_row[1] == a.line_of_row[2]
    assert len(set(a.line_of_row.tolist())) == 3
    assert a.side_of_row[1] != a.side_of_row[2]
    n_sides = dict(zip(a.plants.plant_id.tolist(), a.plants.n_sides.tolist(), strict=True))
    for pid, r in zip(a.plant_of_tree.tolist(), trees.row_id.tolist(), strict=True):
        assert n_sides[pid] == (2 if r in (1, 2) else 1)
    assert np.all(a.plants.status == PlantStatus.PRESENT.value)
    # the plant is at the mean trunk of its sides: the sides' lateral biases cancel
    p = a.plants
    pos = p.index_of(a.plant_of_tree)
    for pid in np.unique(a.plant_of_tree[np.isin(trees.row_id, [1, 2])])[:5]:
        sel = a.plant_of_tree == pid
        assert np.isclose(p.x[pos[sel][0]], trees.x[sel].mean())
        assert np.isclose(p.y[pos[sel][0]], trees.y[sel].mean())


def test_ids_follow_line_then_position_and_attributes_are_largest_side() -> None:
    trees, rows, truth, _ = synthetic(seed=3)
    a = associate_plants(trees, rows, first_plant_id=100)
    p = a.plants
    assert p.plant_id.tolist() == list(range(100, 100 + len(p)))
    order = np.lexsort((p.along_m, p.line_id))
    assert np.array_equal(order, np.arange(len(p)))
    for pid in p.plant_id[:10].tolist():
        sel = a.plant_of_tree == pid
        k = int(p.index_of(np.array([pid]))[0])
        assert p.height[k] == trees.height[sel].max()


def test_passes_are_matched_by_geometry_not_by_order() -> None:
    trees, rows, truth, _ = synthetic(sides=((1, 1), (0, -1), (2, 1), (1, -1)), seed=5)
    a = associate_plants(trees, rows)
    assert _partition(a.plant_of_tree) == _partition(truth)
    assert a.line_of_row[0] == a.line_of_row[3]
    assert len({a.line_of_row[1], a.line_of_row[2], a.line_of_row[0]}) == 3


def test_a_tree_seen_from_one_side_only_is_a_one_sided_plant() -> None:
    trees, rows, truth, _ = synthetic(drop={1: {7, 12}}, seed=1)
    a = associate_plants(trees, rows)
    assert _partition(a.plant_of_tree) == _partition(truth)
    lonely = np.isin(truth, [1 * 30 + 7, 1 * 30 + 12])
    pids = np.unique(a.plant_of_tree[lonely])
    assert pids.size == 2
    assert np.all(a.plants.n_sides[a.plants.index_of(pids)] == 1)


def test_a_merged_crown_joins_a_plant_instead_of_becoming_a_false_one() -> None:
    trees, rows, truth, _ = synthetic(n_lines=2, sides=((1, 1), (1, -1)), seed=2)
    # side 0 saw trees 10 and 11 of line 1 as one segment with its trunk estimate between them
    a_i = np.flatnonzero((trees.row_id == 0) & (truth == 30 + 10))[0]
    b_i = np.flatnonzero((trees.row_id == 0) & (truth == 30 + 11))[0]
    keep = np.ones(len(trees), bool)
    keep[b_i] = False
    x = trees.x.copy()
    y = trees.y.copy()
    x[a_i], y[a_i] = 0.5 * (trees.x[a_i] + trees.x[b_i]), 0.5 * (trees.y[a_i] + trees.y[b_i])
    lo = min(trees.slice_start[a_i], trees.slice_start[b_i])
    hi = max(trees.slice_stop[a_i], trees.slice_stop[b_i])
    s_m = trees.s_m.copy()
    s_m[a_i] = 0.5 * (trees.s_m[a_i] + trees.s_m[b_i])
    cols = {
        c: trees.column(c).copy()
        for c in (
            "tree_id",
            "row_id",
            "index",
            "width",
            "height",
            "volume",
            "n_points",
            "small",
            "time",
            "slice_start",
            "slice_stop",
        )
    }
    cols.update(x=x, y=y, s_m=s_m)
    cols["slice_start"][a_i], cols["slice_stop"][a_i] = lo, hi
    merged = TreeTable.from_columns(
        {c: v[keep] for c, v in cols.items()},
        trees.height_signature.take(np.flatnonzero(keep)),
        trees.volume_signature.take(np.flatnonzero(keep)),
    )
    a = associate_plants(merged, rows)
    assert len(a.plants) == 30  # not 31: the merged segment is no plant of its own
    t = truth[keep]
    m = np.flatnonzero(keep) == a_i
    others = a.plant_of_tree[(t == 30 + 10) | (t == 30 + 11)]
    assert a.plant_of_tree[m][0] in set(others.tolist())


def test_plant_reach_limits_association() -> None:
    trees, rows, truth, _ = synthetic(noise=0.15, seed=4)
    a = associate_plants(trees, rows, InventoryConfig(plant_reach_m=0.01))
    assert len(a.plants) == len(trees)  # nothing within reach: every side tree is its own plant


def _greedy_oracle(
    pairs: np.ndarray, pass_of: np.ndarray, x: np.ndarray, y: np.ndarray, reach: float
) -> np.ndarray:
    groups = [{i} for i in range(x.size)]
    where = list(range(x.size))
    d = np.hypot(x[pairs[:, 0]] - x[pairs[:, 1]], y[pairs[:, 0]] - y[pairs[:, 1]])
    for k in np.argsort(d, kind="stable"):
        a, b = where[pairs[k, 0]], where[pairs[k, 1]]
        if a == b:
            continue
        ga, gb = groups[a], groups[b]
        ca = np.array([[x[i], y[i]] for i in ga]).mean(axis=0)
        cb = np.array([[x[i], y[i]] for i in gb]).mean(axis=0)
        if np.hypot(*(ca - cb)) > reach or {pass_of[i] for i in ga} & {pass_of[i] for i in gb}:
            continue
        ga |= gb
        for i in gb:
            where[i] = a
        groups[b] = set()
    return np.array(where)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_greedy_clusters_match_a_brute_force_oracle(seed: int) -> None:
    rng = np.random.default_rng(seed)
    print("seed", seed)
    n = 60
    x, y = rng.uniform(0, 6, n), rng.uniform(0, 6, n)
    pass_of = rng.integers(0, 4, n)
    pairs = np.array(
        [
            (i, j)
            for i in range(n)
            for j in range(i + 1, n)
            if np.hypot(x[i] - x[j], y[i] - y[j]) <= 1.5
        ]
    )
    order = np.argsort(
        np.hypot(x[pairs[:, 0]] - x[pairs[:, 1]], y[pairs[:, 0]] - y[pairs[:, 1]]), kind="stable"
    )
    got = _greedy_clusters(pairs[:, 0], pairs[:, 1], order.astype(np.int64), pass_of, x, y, 1.5)
    assert _partition(got) == _partition(_greedy_oracle(pairs, pass_of, x, y, 1.5))
    for lab in np.unique(got):  # at most one tree per pass in a cluster
        members = pass_of[got == lab]
        assert members.size == np.unique(members).size


@settings(max_examples=200, deadline=None)
@given(
    n=st.integers(0, 120),
    r=st.floats(0.05, 6.0),
    offset=st.sampled_from([0.0, -350.0, 5.9e6]),
    snap=st.booleans(),
    dup=st.booleans(),
    seed=st.integers(0, 2**31),
)
def test_pairs_within_are_the_kdtrees_pairs(
    n: int, r: float, offset: float, snap: bool, dup: bool, seed: int
) -> None:
    """The grid pairs equal scipy's cKDTree.query_pairs, with points at exactly ``r`` (snapped to
    a grid of ``r``), repeated points and map-sized coordinates."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(seed)
    xy = rng.uniform(-15, 15, (n, 2)) + offset
    if snap:
        xy = np.round(xy / r) * r
    if dup and n:
        xy[: n // 3] = xy[0]
    got = pairs_within(xy, r)
    want = sorted(cKDTree(xy).query_pairs(r)) if n > 1 else []
    assert got.dtype == np.int64 and got.shape == (len(want), 2)
    assert got.tolist() == [list(p) for p in want]


def test_pairs_within_checks_its_input_and_spreads_wide() -> None:
    with pytest.raises(ValueError, match="finite"):
        pairs_within(np.array([[0.0, np.nan], [1.0, 1.0]]), 1.0)
    with pytest.raises(ValueError, match="positive"):
        pairs_within(np.zeros((3, 2)), 0.0)
    # millimetre reach over a 5000 km spread: wider cells, the same pairs
    spread = np.array([[0.0, 0.0], [1e-4, 0.0], [4e6, 3e6], [4e6, 3e6 + 2e-4], [4e6, 3e6 + 2e-3]])
    assert pairs_within(spread, 1e-3).tolist() == [[0, 1], [2, 3]]
