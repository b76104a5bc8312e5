"""Row passes (paper 3.1) as field driving makes them: gear changes, stops, partial rows; the
fast projection of points onto a pass's path against the KD-tree reference."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from treeloc.rows import (
    RowConfig,
    RowPass,
    _row_coordinates_kdtree,
    find_row_passes,
    pass_point_indices,
    pass_points,
    row_coordinates,
)
from treeloc.survey import Trajectory

RATE_HZ = 50.0
SEED = 20261213


# --- synthetic trajectories -------------------------------------------------------------------


def _move(x0: float, x1: float, v_max: float = 1.2, accel: float = 0.6) -> np.ndarray:
    """Positions along a line from x0 to x1 at RATE_HZ, from standstill to standstill."""
    dist = abs(x1 - x0)
    t_acc = min(v_max / accel, np.sqrt(dist / accel))
    v_peak = accel * t_acc
    t_cruise = max(0.0, (dist - accel * t_acc**2) / v_peak)
    total = 2 * t_acc + t_cruise
    t = np.arange(1, int(np.ceil(total * RATE_HZ)) + 1) / RATE_HZ
    t = np.minimum(t, total)
    d = np.where(
        t < t_acc,
        0.5 * accel * t**2,
        np.where(
            t < t_acc + t_cruise,
            0.5 * accel * t_acc**2 + v_peak * (t - t_acc),
            dist - 0.5 * accel * np.maximum(total - t, 0.0) ** 2,
        ),
    )
    return x0 + np.sign(x1 - x0) * d


def _hold(x: float, seconds: float) -> np.ndarray:
    return np.full(int(round(seconds * RATE_HZ)), x)


def _trajectory(
    x: np.ndarray, y: np.ndarray | None = None, yaw: np.ndarray | float = 0.0, noise_m: float = 0.0
) -> Trajectory:
    """A trajectory along x (metres) at RATE_HZ, heading ``yaw`` (radians)."""
    n = x.shape[0]
    y = np.zeros(n) if y is None else y
    rng = np.random.default_rng(SEED)
    xyz = np.column_stack([x, y, np.zeros(n)]) + rng.normal(0.0, noise_m, (n, 3)) * [1, 1, 0]
    rpy = np.zeros((n, 3))
    rpy[:, 2] = yaw
    return Trajectory(time=1000.0 + np.arange(n) / RATE_HZ, xyz=xyz, rpy=rpy)


def _gears(rows: list[RowPass]) -> list[int]:
    return [r.gear for r in rows]


CFG = RowConfig()


def test_gear_flip_without_a_stop_splits_the_pass() -> None:
    # forward to x = 30, then straight back in reverse gear (heading kept, motion flipped)
    x = np.concatenate([[0.0], _move(0.0, 30.0), _move(30.0, 0.0)])
    rows = find_row_passes(_trajectory(x), CFG)
    assert _gears(rows) == [1, -1]
    t_flip = 1000.0 + (np.argmax(x) / RATE_HZ)
    assert rows[0].t_end <= t_flip <= rows[1].t_start
    assert rows[1].t_start - rows[0].t_end < 1.0
    for r in rows:
        assert r.length_m == pytest.approx(30.0, abs=0.5)
        assert abs(r.heading) < 1e-6  # the vehicle faces +x throughout
    # s runs in the direction of travel: the reverse pass starts at the far end
    assert rows[0].path_xy[0, 0] < 1.0 and rows[1].path_xy[0, 0] > 29.0
    np.testing.assert_allclose(rows[1].sensor_normal(1), [0.0, -1.0], atol=1e-12)


def test_stop_then_on_the_same_way_is_one_pass_and_its_points_are_dropped() -> None:
    x = np.concatenate([[0.0], _move(0.0, 20.0), _hold(20.0, 3.0), _move(20.0, 40.0)])
    traj = _trajectory(x, noise_m=0.002)
    rows = find_row_passes(traj, CFG)
    assert _gears(rows) == [1]
    (stop,) = rows[0].stops
    still = traj.time[np.abs(x - 20.0) < 1e-9]
    assert stop[0] <= still[0] + 0.5 and stop[1] >= still[-1] - 0.5
    assert stop[1] - stop[0] >= 2.5
    # no arc length gained while standing: the path is the ground covered
    assert rows[0].length_m == pytest.approx(40.0, abs=0.5)
    # points stamped during the stop belong to no pass; the rest of the run to this one
    t = np.linspace(traj.time[0], traj.time[-1], 20001)
    which = pass_points(t, rows)
    in_stop = (t >= stop[0]) & (t <= stop[1])
    assert np.all(which[in_stop] == -1)
    inside = (t >= rows[0].t_start) & (t <= rows[0].t_end) & ~in_stop
    assert np.all(which[inside] == 0)
    (idx,) = pass_point_indices(t, rows)
    np.testing.assert_array_equal(idx, np.flatnonzero(which == 0))


def test_a_short_halt_is_not_a_stop() -> None:
    x = np.concatenate([[0.0], _move(0.0, 20.0), _hold(20.0, 0.3), _move(20.0, 40.0)])
    rows = find_row_passes(_trajectory(x), CFG)
    assert _gears(rows) == [1] and rows[0].stops.shape == (0, 2)


def test_stop_then_back_in_reverse_gear_is_two_passes() -> None:
    x = np.concatenate([[0.0], _move(0.0, 30.0), _hold(30.0, 2.0), _move(30.0, 0.0)])
    traj = _trajectory(x)
    rows = find_row_passes(traj, CFG)
    assert _gears(rows) == [1, -1]
    still = traj.time[np.abs(x - 30.0) < 1e-9]
    assert rows[0].t_end <= still[0] + 0.1 and rows[1].t_start >= still[-1] - 0.1
    assert all(r.stops.shape == (0, 2) for r in rows)  # the stop lies between the passes


def test_reverse_gear_pass_alone() -> None:
    # facing +x while backing from x = 40 to 0
    x = np.concatenate([[40.0], _move(40.0, 0.0)])
    (row,) = find_row_passes(_trajectory(x), CFG)
    assert row.gear == -1 and abs(row.heading) < 1e-6
    assert row.path_xy[0, 0] > 39.0 and row.path_xy[-1, 0] < 1.0


def _u_turn():  # type: ignore[no-untyped-def]
    """Forward along y = 0, a half circle of radius 3.5 m at 1.2 m/s, forward back along y = 7."""
    v = 1.2
    a = np.arange(0.0, 40.0, v / RATE_HZ)
    arc = np.arange(0.0, np.pi, v / 3.5 / RATE_HZ)
    xs = np.concatenate([a, 40.0 + 3.5 * np.sin(arc), 40.0 - a])
    ys = np.concatenate([np.zeros_like(a), 3.5 - 3.5 * np.cos(arc), np.full_like(a, 7.0)])
    yaw = np.concatenate([np.zeros_like(a), arc, np.full_like(a, np.pi)])
    return _trajectory(xs, ys, yaw)


def test_headland_u_turn_still_splits_by_heading() -> None:
    rows = find_row_passes(_u_turn(), CFG)
    assert _gears(rows) == [1, 1]
    assert abs(np.cos(rows[0].heading - rows[1].heading) + 1.0) < 1e-6


def test_partial_rows_leaving_an_alley_mid_row_ends_the_pass() -> None:
    # along y = 0 to x = 30, then across into the next alley (y = 7) through a gap, same heading
    v = 1.2
    xs = np.arange(0.0, 80.0, v / RATE_HZ)
    u = np.clip((xs - 30.0) / 10.0, 0.0, 1.0)
    ys = 7.0 * (3 * u**2 - 2 * u**3)
    yaw = np.arctan(np.gradient(ys, xs))
    rows = find_row_passes(_trajectory(xs, ys, yaw), CFG)
    assert _gears(rows) == [1, 1]
    first, second = rows
    assert np.all(np.abs(first.path_xy[:, 1]) < 0.5) and first.path_xy[-1, 0] <= 31.0
    assert np.all(np.abs(second.path_xy[:, 1] - 7.0) < 0.5) and second.path_xy[0, 0] >= 39.0
    # without the alley change the same drive is one pass (heading and gear agree)
    (whole,) = find_row_passes(_trajectory(xs), CFG)
    assert whole.length_m == pytest.approx(xs[-1], abs=0.5)


@pytest.mark.parametrize("shift_m", [0.0, 7.0])
def test_a_gap_in_the_poses_is_one_pass_only_if_the_path_goes_on(shift_m: float) -> None:
    # 40 m along y = 0, 3 s without poses, then on from x = 44 along y = shift_m, same heading
    v = 1.2
    xs = np.arange(0.0, 84.0, v / RATE_HZ)
    ys = np.where(xs > 42.0, shift_m, 0.0)
    keep = (xs < 40.0) | (xs >= 44.0)
    traj = _trajectory(xs[keep], ys[keep])
    traj = Trajectory(traj.time + np.where(xs[keep] >= 44.0, 3.0, 0.0), traj.xyz, traj.rpy)
    rows = find_row_passes(traj, CFG)
    assert _gears(rows) == ([1] if shift_m == 0.0 else [1, 1])
    if shift_m:
        assert rows[0].path_xy[-1, 0] < 40.0 and rows[1].path_xy[0, 0] >= 44.0


# --- projection: bounded local search against the KD-tree reference --------------------------


def _wobbly_pass(
    rng: np.random.Generator, length_m: float = 60.0, amplitude_m: float = 0.8
) -> tuple[Trajectory, RowPass]:
    v = 1.3
    x = np.arange(0.0, length_m, v / RATE_HZ)
    phase = rng.uniform(0, 2 * np.pi, 3)
    y = amplitude_m * (
        np.sin(x / 3.0 + phase[0])
        + 0.5 * np.sin(x / 1.3 + phase[1])
        + 0.3 * np.sin(x / 11.0 + phase[2])
    )
    traj = _trajectory(x, y, np.arctan(np.gradient(y, x)) + rng.normal(0, 0.02, x.size))
    # swerves of a few metres' radius: one pass only with the turn tests off
    loose = RowConfig(max_yaw_rate_rad_s=5.0, max_heading_deviation_rad=1.2, min_bend_radius_m=0.1)
    (row,) = find_row_passes(traj, loose)
    return traj, row


@pytest.mark.parametrize("guess", ["scan pose", "random time"])
def test_projection_equals_the_kdtree_one_on_wobbly_paths(guess: str) -> None:
    rng = np.random.default_rng(SEED)
    for _ in range(5):
        traj, row = _wobbly_pass(rng)
        n = 20000
        # points on the scan planes of random scans, near and far, both sides, beyond the ends
        k = rng.integers(0, len(traj), n)
        t = traj.time[k] + rng.uniform(0, 1 / RATE_HZ, n)
        yaw = traj.yaw[k] + rng.normal(0, 0.05, n)
        r = rng.choice([-1, 1], n) * rng.uniform(0.0, 30.0, n)
        xy = traj.xyz[k, :2] + r[:, None] * np.column_stack([np.sin(yaw), -np.cos(yaw)])
        xy[:200] = rng.uniform([-10, -20], [70, 20], (200, 2))
        if guess == "random time":
            t = rng.uniform(traj.time[0] - 5, traj.time[-1] + 5, n)
        s_fast, lat_fast = row_coordinates(xy, row, 1, t)
        s_ref, lat_ref = _row_coordinates_kdtree(xy, row, 1)
        np.testing.assert_allclose(s_fast, s_ref, rtol=0, atol=1e-3)
        np.testing.assert_allclose(lat_fast, lat_ref, rtol=0, atol=1e-3)
        # the kernel in the calling thread alone (passes mapped side by side): same numbers
        s_one, lat_one = row_coordinates(xy, row, 1, t, parallel=False)
        np.testing.assert_array_equal(s_one, s_fast)
        np.testing.assert_array_equal(lat_one, lat_fast)


def test_projection_equals_the_kdtree_one_on_simulated_surveys() -> None:
    from treeloc.simulate import VehicleConfig, simulate

    wobbly = VehicleConfig(lateral_wobble_m=0.5, yaw_wobble_deg=3.0)
    for scenario, vehicle in (("map", None), ("stopreverse", wobbly)):
        sim = simulate(scenario, orchard_seed=1, seed=3, small=True, vehicle=vehicle)
        rows = find_row_passes(sim.survey.trajectory, CFG)
        assert rows
        for row, idx in zip(rows, pass_point_indices(sim.survey.gps_time, rows), strict=True):
            xy, t = sim.survey.xyz[idx, :2], sim.survey.gps_time[idx]
            for side in (1, -1):
                s_fast, lat_fast = row_coordinates(xy, row, side, t)
                s_ref, lat_ref = _row_coordinates_kdtree(xy, row, side)
                assert np.abs(s_fast - s_ref).max() < 1e-3
                assert np.abs(lat_fast - lat_ref).max() < 1e-3


# --- curved rows ------------------------------------------------------------------------------

BEND_RADIUS_M = 150.0


def _arc_drive(length_m: float, gear: int = 1, v: float = 1.2) -> Trajectory:
    """Along a circle of radius BEND_RADIUS_M centred on (0, R), bending left from the origin;
    in reverse gear the vehicle faces against its motion."""
    a = np.arange(0.0, length_m, v / RATE_HZ) / BEND_RADIUS_M
    xs, ys = BEND_RADIUS_M * np.sin(a), BEND_RADIUS_M * (1.0 - np.cos(a))
    return _trajectory(xs, ys, a + (0.0 if gear > 0 else np.pi))


@pytest.mark.parametrize("gear", [1, -1])
def test_a_gently_bending_row_is_one_pass_however_far_its_heading_turns(gear: int) -> None:
    # 120 m along a 150 m radius: the heading turns 0.8 rad, more than twice the join tolerance
    (row,) = find_row_passes(_arc_drive(120.0, gear), CFG)
    assert row.gear == gear and row.length_m == pytest.approx(120.0, abs=0.5)
    # the mean heading is the one half way (wrapped); the tangent turns with the bend
    mid = 60.0 / BEND_RADIUS_M + (0.0 if gear > 0 else np.pi)
    assert abs(np.sin(row.heading - mid)) < 0.01 and np.cos(row.heading - mid) > 0
    t = row.tangent(np.array([10.0, 110.0]))
    np.testing.assert_allclose(np.arctan2(t[:, 1], t[:, 0]), [10.0 / 150, 110.0 / 150], atol=0.01)


def test_a_headland_u_turn_splits_passes_by_its_bend_even_at_a_low_yaw_rate() -> None:
    # the yaw-rate test is off, so only the bend (tighter than min_bend_radius_m) can split
    no_yaw_rate = RowConfig(max_yaw_rate_rad_s=50.0)
    first, second = find_row_passes(_u_turn(), no_yaw_rate)
    assert np.all(np.abs(first.path_xy[:, 1]) < 0.3) and first.length_m > 30.0
    assert np.all(np.abs(second.path_xy[:, 1] - 7.0) < 0.3) and second.length_m > 30.0
    # the same drive through a bend of the minimal radius (not a turn) is one pass
    bend = RowConfig(max_yaw_rate_rad_s=50.0, min_bend_radius_m=3.0)
    assert len(find_row_passes(_u_turn(), bend)) == 1


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    gear=st.sampled_from([1, -1]),
    side=st.sampled_from([1, -1]),
    timed=st.booleans(),
)
def test_to_xy_inverts_row_coordinates_on_a_curved_pass(
    seed: int, gear: int, side: int, timed: bool
) -> None:
    (row,) = find_row_passes(_arc_drive(100.0, gear), CFG)
    rng = np.random.default_rng(seed)
    n = 500
    # points near the arc (within the reach of a scan), inside and outside the bend
    ang = rng.uniform(0.0, 100.0, n) / BEND_RADIUS_M
    r = BEND_RADIUS_M + rng.uniform(-12.0, 12.0, n)
    xy = np.column_stack([r * np.sin(ang), BEND_RADIUS_M - r * np.cos(ang)])
    t = 1000.0 + ang * BEND_RADIUS_M / 1.2 if timed else None
    s, lat = row_coordinates(xy, row, side, t)
    np.testing.assert_allclose(row.to_xy(s, lat, side), xy, rtol=0, atol=0.01)
    # s is arc length along the path in the direction of travel, lateral the distance across
    # the bend: the right of the yaw is the outside of this left bend in forward gear, its
    # inside in reverse gear (the vehicle faces against its motion)
    np.testing.assert_allclose(s, ang * BEND_RADIUS_M, rtol=0, atol=0.1)
    np.testing.assert_allclose(lat, side * gear * (r - BEND_RADIUS_M), rtol=0, atol=0.01)
    # the local sensor normal is the one lateral is measured along
    step = row.to_xy(s, lat + 1.0, side) - row.to_xy(s, lat, side)
    np.testing.assert_allclose(step, row.sensor_normal(side, s), rtol=0, atol=1e-9)


@pytest.mark.parametrize("gear", [1, -1])
def test_path_yaw_near_is_the_local_heading_along_a_bend(gear: int) -> None:
    from treeloc.rows import path_yaw_near

    (row,) = find_row_passes(_arc_drive(120.0, gear), CFG)
    ang = np.array([5.0, 40.0, 80.0, 115.0]) / BEND_RADIUS_M
    trunks = (BEND_RADIUS_M + 3.5) * np.column_stack([np.sin(ang), -np.cos(ang)])
    trunks[:, 1] += BEND_RADIUS_M
    yaw = path_yaw_near(row.path_xy, row.gear, trunks)
    want = ang + (0.0 if gear > 0 else np.pi)
    np.testing.assert_allclose(np.sin(yaw - want), 0.0, atol=0.01)
    assert np.all(np.cos(yaw - want) > 0)


@settings(max_examples=300, deadline=None)
@given(
    n=st.integers(0, 300),
    span=st.sampled_from([1, 3, 40, 1000, 300_000, 2**40]),
    levels=st.sampled_from([1, 4, 0]),  # 0: continuous secondary keys
    seed=st.integers(0, 2**32 - 1),
)
def test_the_column_sort_is_numpys_lexsort(n: int, span: int, levels: int, seed: int) -> None:
    """Runs of equal columns short and long (insertion and merge sort), ties in height, wide
    and negative column ranges (several radix passes): np.lexsort's order, exactly."""
    from treeloc._rows_kernels import lexsort_int_float

    rng = np.random.default_rng(seed)
    col = rng.integers(-span // 2, span // 2 + 1, n)
    if n and seed % 3 == 0:
        col[: n // 2] = col[0]  # one long run
    hh = rng.integers(0, levels, n).astype(np.float64) if levels else rng.normal(0, 1, n)
    np.testing.assert_array_equal(lexsort_int_float(col, hh), np.lexsort((hh, col)))
