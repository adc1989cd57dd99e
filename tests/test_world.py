"""The world model (companion.world): sonar decoding and evidence on a 5 x 5 grid, by hand.

The fish sits at the centre of cell (2, 0), i.e. (north, east) = (-2.5, 0.5); a
beam at bearing 90 (east) runs along row 2. A range of 1.5 m puts the return on
the west face of cell (2, 2): the beam crosses (2, 1) (a miss, -0.4) and stops
in (2, 2) (a hit, +0.9).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.grid import GridSpec
from companion.world import (
    BLOCKED_AT,
    HIT,
    MISS,
    UINT16_MAX,
    BadScan,
    Change,
    Scan,
    WorldView,
)

SPEC = GridSpec(rows=5, cols=5, cell_m=1.0, origin_lat=33.8103, origin_lon=-118.3939)
FISH_N, FISH_E = SPEC.cell_center_ne((2, 0))
EAST_HIT = Scan(bearings_deg=(90.0,), ranges_m=(1.5,), max_range_m=5.0)  # return from cell (2, 2)
EAST_FREE = Scan(bearings_deg=(90.0,), ranges_m=(None,), max_range_m=5.0)  # nothing within 5 m


def ping(world: WorldView, scan: Scan = EAST_HIT, now: float = 0.0, ignore=frozenset()) -> Change:
    return world.integrate(scan, FISH_N, FISH_E, set(ignore), now=now)


# ---- Scan.decode -----------------------------------------------------------


def test_decode_skips_unused_sectors_and_reads_max_plus_one_as_nothing_seen():
    # sector 0 unused, sector 1 a 3 m return, sector 2 max_distance + 1 (the whole beam free)
    scan = Scan.decode([UINT16_MAX, 300, 501], 10.0, -10.0, 10, 500, heading_deg=0.0)
    assert scan == Scan(bearings_deg=(0.0, 10.0), ranges_m=(3.0, None), max_range_m=5.0)


def test_decode_adds_the_heading_to_every_bearing():
    scan = Scan.decode([200, 200], 15.0, -7.5, 10, 500, heading_deg=90.0)
    assert scan.bearings_deg == (82.5, 97.5)


def test_decode_skips_readings_below_min_and_zero():
    scan = Scan.decode([5, 0, 120], 10.0, 0.0, 10, 500, heading_deg=0.0)
    assert scan == Scan(bearings_deg=(20.0,), ranges_m=(1.2,), max_range_m=5.0)


@pytest.mark.parametrize("increment, offset", [(0.0, 0.0), (math.nan, 0.0), (-5.0, 0.0), (10.0, math.nan)])
def test_decode_refuses_angles_that_make_no_scan(increment, offset):
    with pytest.raises(BadScan):
        Scan.decode([100], increment, offset, 10, 500, heading_deg=0.0)


def test_decode_refuses_an_empty_range():
    with pytest.raises(BadScan, match="500/500"):
        Scan.decode([100], 10.0, 0.0, 500, 500, heading_deg=0.0)


# ---- evidence ------------------------------------------------------------------


def test_one_return_does_not_block_a_cell_two_do():
    world = WorldView(SPEC)
    assert ping(world) == Change()
    assert world.logodds[2, 2] == pytest.approx(HIT)
    assert world.logodds[2, 1] == pytest.approx(MISS)  # the beam passed it
    assert ping(world, now=4.0) == Change(blocked={(2, 2)})
    assert world.logodds[2, 2] == pytest.approx(2 * HIT)
    assert world.sonar_blocked() == {(2, 2)}
    assert world.seen_at == {(2, 2): 4.0}
    assert int(world.blocked.sum()) == 1


def test_a_blocked_cell_clears_after_enough_misses():
    world = WorldView(SPEC)
    for _ in range(4):  # 4 x 0.9 clamps to 3.0
        ping(world)
    assert world.logodds[2, 2] == pytest.approx(3.0)
    for _ in range(5):  # 2.6, 2.2, 1.8, 1.4, 1.0: still blocked (it cleared below CLEAR_AT only)
        assert ping(world, EAST_FREE) == Change()
    assert ping(world, EAST_FREE) == Change(cleared={(2, 2)})  # 0.6 < 0.7
    assert not world.blocked.any()
    assert ping(world) == Change(blocked={(2, 2)})  # 0.6 + 0.9 reaches BLOCKED_AT again


def test_a_beam_that_grazes_a_cell_adds_no_miss_there():
    world = WorldView(SPEC)
    # from the centre of (2, 0), east-north-east (one row up per six columns): the beam leaves row 2
    # at column 3.5 and runs out of range 0.21 cells into (1, 3), less than GRAZE_CELLS
    bearing = 90.0 - math.degrees(math.atan2(1, 6))
    world.integrate(Scan((bearing,), (None,), 3.25), FISH_N, FISH_E)
    assert world.logodds[2, 1] == pytest.approx(MISS) and world.logodds[2, 2] == pytest.approx(MISS)
    assert world.logodds[1, 3] == 0.0  # grazed
    assert world.logodds[2, 3] == pytest.approx(MISS)


def test_a_hit_explained_by_a_charted_cell_adds_nothing():
    chart = np.zeros(SPEC.shape, bool)
    chart[2, 2] = True
    world = WorldView(SPEC, chart)
    assert ping(world) == Change()
    assert ping(world) == Change()
    assert world.logodds[2, 2] == 0.0
    assert world.blocked[2, 2] and world.sonar_blocked() == set()
    assert world.logodds[2, 1] == pytest.approx(2 * MISS)


def test_charted_cells_stay_blocked_whatever_the_beams_say():
    chart = np.zeros(SPEC.shape, bool)
    chart[2, 3] = True
    world = WorldView(SPEC, chart)
    for _ in range(10):
        assert ping(world, EAST_FREE) == Change()
    assert world.blocked[2, 3] and world.logodds[2, 3] == 0.0


def test_ignored_cells_take_no_evidence():
    world = WorldView(SPEC)
    for _ in range(3):
        assert ping(world, ignore={(2, 2)}) == Change()  # another fish's echo
    assert world.logodds[2, 2] == 0.0


def test_reported_cells_count_as_confirmed():
    world = WorldView(SPEC)
    assert world.add_reported([[0, 4]], now=1.0) == Change(blocked={(0, 4)})
    assert world.logodds[0, 4] == BLOCKED_AT


# ---- planning grid ---------------------------------------------------------


def test_planning_grid_grows_recent_cells_by_one_and_forgets_old_ones():
    world = WorldView(SPEC)
    ping(world, now=10.0)
    ping(world, now=10.0)  # (2, 2) blocked at t = 10
    grown = world.planning_grid(now=15.0, recent_s=10.0)
    expected = np.zeros(SPEC.shape, bool)
    expected[1:4, 1:4] = True  # (2, 2) and its 8 neighbours
    assert (grown == expected).all()
    assert not world.blocked[1, 1]  # the belief itself is not grown
    later = world.planning_grid(now=20.5, recent_s=10.0)
    assert np.argwhere(later).tolist() == [[2, 2]]


def test_planning_grid_clips_at_the_edge_and_leaves_the_chart_alone():
    chart = np.zeros(SPEC.shape, bool)
    chart[4, 0] = True
    world = WorldView(SPEC, chart)
    world.add_reported([[0, 4]], now=0.0)
    assert np.argwhere(world.planning_grid(now=1.0, recent_s=10.0)).tolist() == [
        [0, 3], [0, 4], [1, 3], [1, 4], [4, 0]]


def _shuttle_world():
    """A 1-cell obstacle stepping east along row 5 one cell per second, seen by returns at each step."""
    from companion.grid import GridSpec
    from companion.world import WorldView

    w = WorldView(GridSpec(10, 10, 1.0, 33.0, -118.0))
    for t, col in enumerate(range(2, 6)):
        w.add_reported([(5, col)], now=float(t))
        if col > 2:
            w._apply({(5, col - 1): -10.0}, set(), float(t))  # the cell it left is seen free
    return w


def test_a_cell_that_steps_along_and_leaves_free_cells_behind_is_a_moving_obstacle():
    ob, = _shuttle_world().moving_obstacles(now=3.0)
    assert ob.rc == (5.5, 5.5) and ob.t_seen == 3.0
    assert abs(ob.velocity[0]) < 1e-9 and abs(ob.velocity[1] - 1.0) < 1e-9  # one cell per second, east


def test_its_predicted_way_is_reserved_ahead_with_a_berth_and_a_window_that_widens():
    res = _shuttle_world().predicted_reservations(now=3.0, horizon_s=2.0, speed_error=0.5, pad_cells=0.5)
    windows = {c: (lo, hi) for c, lo, hi in res}
    assert len(windows) == len(res)  # one window per cell

    def held(cell, t):
        return cell in windows and windows[cell][0] <= t <= windows[cell][1]

    # one second ahead it is in (5, 6): that cell and its neighbours are held at t = 4
    assert held((5, 6), 4.0) and held((4, 7), 4.0) and held((6, 5), 4.0)
    assert held((5, 5), 3.0)  # where it is now
    assert not held((5, 3), 3.0) and not held((5, 4), 5.5)  # behind it (the berth of its cell: until 5 s)
    # (5, 9) is held as the berth of (5, 8), 2.5..3.5 ahead, from (2.5 - 0.5) / 1.5 s on; (5, 9)'s own
    # window would open after the 2 s horizon
    assert windows[(5, 9)][0] == pytest.approx(3.0 + 2.0 / 1.5)
    # each cell holds the union of its own window and its neighbours': (5, 6) from (5, 5)'s to (5, 7)'s
    assert windows[(5, 6)] == pytest.approx((3.0 - 1.0 / 0.5, 3.0 + 3.0 / 0.5))


def test_the_window_of_a_cell_on_its_way_opens_and_closes_with_the_speed_error():
    res = _shuttle_world().predicted_reservations(now=3.0, horizon_s=2.0, berth=0, speed_error=0.5, pad_cells=0.5)
    windows = {c: (lo, hi) for c, lo, hi in res}
    # (5, 6) spans 0.5..1.5 cells ahead: from (0.5 - 0.5) / 1.5 to (1.5 + 0.5) / 0.5 s after t_seen
    assert windows[(5, 6)] == pytest.approx((3.0, 7.0))
    # (5, 7), 1.5..2.5 ahead, opens later and stays longer: the speed error grows with the distance
    assert windows[(5, 7)] == pytest.approx((3.0 + 1.0 / 1.5, 3.0 + 3.0 / 0.5))
    assert (5, 9) not in windows  # 3.5 cells ahead: beyond 2 s even at 1.5 cells/s


def test_a_tight_prediction_holds_only_the_cells_on_its_way():
    res = _shuttle_world().predicted_reservations(now=3.0, horizon_s=3.0, berth=0, speed_error=0.25,
                                                   pad_cells=0.25)
    assert sorted(c for c, _, _ in res) == [(5, 5), (5, 6), (5, 7), (5, 8), (5, 9)]


def test_a_cell_that_becomes_blocked_after_beams_saw_it_free_is_an_obstacle_moving_in():
    from companion.grid import GridSpec
    from companion.world import WorldView

    w = WorldView(GridSpec(10, 10, 1.0, 33.0, -118.0))
    for t, row in enumerate(range(2, 5)):
        w._apply({(row, 6): 2 * MISS}, set(), float(t) - 0.5)  # seen free half a second before
        w._apply({(row, 6): 3 * HIT}, set(), float(t))  # then echoes; never seen to clear (the fish looks on)
    ob, = w.moving_obstacles(now=2.0)
    assert ob.rc == (4.5, 6.5)
    assert ob.velocity == pytest.approx((1.0, 0.0))  # south, a cell a second
    assert w.changes[-1] == (2.0, (4, 6), True, True)


def test_the_velocity_is_fitted_on_the_way_back_after_a_shuttle_turns():
    from companion.grid import GridSpec
    from companion.world import WorldView

    w = WorldView(GridSpec(10, 10, 1.0, 33.0, -118.0))
    for t, col in enumerate([3, 4, 5, 6, 5, 4]):
        w.add_reported([], now=float(t) - 0.5, cleared=[(5, c) for c in range(10) if c != col])  # the one it left
        w._apply({(5, col): 3 * HIT}, set(), float(t))
    ob, = w.moving_obstacles(now=5.0)
    assert ob.rc == (5.5, 4.5)
    assert ob.velocity == pytest.approx((0.0, -1.0))  # west again


def test_a_wall_found_bit_by_bit_is_not_moving():
    from companion.grid import GridSpec
    from companion.world import WorldView

    w = WorldView(GridSpec(10, 10, 1.0, 33.0, -118.0))
    for t, row in enumerate(range(1, 6)):
        w.add_reported([(row, 4)], now=float(t))  # never seen to clear
    assert w.moving_obstacles(now=4.0) == []


def test_one_rock_cell_a_beam_seemed_to_cross_does_not_make_the_rock_move():
    from companion.grid import GridSpec
    from companion.world import WorldView

    w = WorldView(GridSpec(10, 10, 1.0, 33.0, -118.0))
    w._apply({(3, 3): 2 * MISS}, set(), 0.0)  # a beam past the corner, the pose a little stale
    for t, cell in enumerate([(2, 2), (3, 3), (4, 4)]):
        w._apply({cell: 3 * HIT}, set(), 1.0 + t)
    assert [appeared for *_, appeared in w.changes] == [False, True, False]
    assert w.moving_obstacles(now=3.0) == []


def test_a_cell_another_fish_saw_clear_again_clears_here_too():
    from companion.grid import GridSpec
    from companion.world import WorldView

    w = WorldView(GridSpec(5, 5, 1.0, 33.0, -118.0))
    assert w.add_reported([(2, 3)]).blocked == {(2, 3)}
    change = w.add_reported([], cleared=[(2, 3)])
    assert change.cleared == {(2, 3)} and not w.blocked[2, 3]
    assert w.add_reported([], cleared=[(9, 9)]).cleared == set()  # off the grid: ignored


def test_a_hit_outweighs_a_miss_from_another_beam_of_the_same_ping():
    world = WorldView(SPEC)
    both = Scan(bearings_deg=(90.0, 90.0), ranges_m=(1.5, None), max_range_m=5.0)  # hit (2, 2), then pass it
    world.integrate(both, FISH_N, FISH_E)
    assert world.logodds[2, 2] == pytest.approx(HIT)
    assert world.logodds[2, 1] == pytest.approx(MISS) and world.logodds[2, 3] == pytest.approx(MISS)


def test_a_cell_a_fish_is_in_is_water_but_the_chart_stays():
    from companion.grid import GridSpec
    from companion.world import WorldView

    chart = np.zeros((5, 5), bool)
    chart[0, 0] = True
    w = WorldView(GridSpec(5, 5, 1.0, 33.0, -118.0), chart)
    w.add_reported([(2, 3)], now=1.0)
    w.add_reported([(2, 3)], now=2.0)  # seen twice: well above the threshold
    assert w.water_at((2, 3), now=3.0) == Change(cleared={(2, 3)}) and not w.blocked[2, 3]
    assert w.water_at((2, 3), now=4.0) == Change()  # already water
    assert w.water_at((0, 0), now=4.0) == Change() and w.blocked[0, 0]  # a charted rock is not evidence
    assert w.water_at((7, 7), now=4.0) == Change()  # off the grid: ignored
    assert w.add_reported([(2, 3)], now=5.0).blocked == {(2, 3)}  # one new sighting blocks it again
