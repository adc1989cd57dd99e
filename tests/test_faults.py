"""The pure rules for fleet faults, on cases small enough to check by hand: bus loss, clocks, glitches."""

from __future__ import annotations

import logging

from companion import bus
from companion.agent.glitch import PositionCheck
from companion.busloss import bus_lost, silent_hold, within_reach
from companion.clocks import ClockOffsets, own_offset
from companion.conflict import first_conflict
from companion.fleet import FleetState
from companion.grid import GridSpec
from companion.mavlink.vehicle_state import GlobalPosition

GRID = GridSpec(rows=10, cols=10, cell_m=1.0, origin_lat=33.8103, origin_lon=-118.3939)


def row_plan(fish: int, row: int, t0: float = 0.0, seq: int = 1) -> bus.Plan:
    """Fish swimming along ``row`` from col 0 to col 9, one cell a second from ``t0``."""
    return bus.Plan("f", fish, seq, t0, "planned", (row, 0), (row, 9), tuple((row, c) for c in range(10)),
                    tuple(t0 + c for c in range(10)))


def test_the_bus_is_lost_only_when_no_other_fish_was_heard_for_the_timeout():
    assert not bus_lost({}, 100.0, 3.0)  # nobody ever heard: maybe a fleet all in this process
    assert not bus_lost({2: 97.5, 3: 90.0}, 100.0, 3.0)  # fish 2 still heard: fish 3 is the one not heard
    assert bus_lost({2: 96.9, 3: 90.0}, 100.0, 3.0)


def test_reach_is_by_cells_within_two_and_ignores_what_the_other_fish_has_left():
    own = [(5, c) for c in range(3, 8)]
    assert within_reach(own, [row_plan(2, 7)], 0.0).fish == 2  # two rows away
    assert within_reach(own, [row_plan(2, 8)], 0.0) is None  # three rows away
    # along row 7, but by t = 9.5 it is in its last cell (7, 9): two columns from (5, 7)
    assert within_reach(own, [row_plan(2, 7)], 9.5).fish == 2
    assert within_reach([(5, 3)], [row_plan(2, 7)], 9.5) is None


def test_a_fish_not_heard_holds_its_plan_from_its_last_pose_up_to_where_it_can_have_got():
    held = silent_hold(row_plan(2, 4), since_s=2.5, at=(4.5, 2.5), until_s=5.2, spec=GRID)
    # occupied over [2.5, 5.2]: cells 2 (from t=2 to 3) to 5 (from t=5); and the cell it was in
    assert (held.status, sorted(held.cells), held.times) == ("holding", [(4, 2), (4, 3), (4, 4), (4, 5)], (2.5,) * 4)
    # held for good: a plan through (4, 3) at t = 60 runs into it; the plan it came from does not say so
    later = bus.Plan("f", 3, 1, 50.0, "planned", (0, 3), (9, 3), tuple((r, 3) for r in range(10)),
                     tuple(55.0 + r for r in range(10)))
    assert first_conflict(later, held, 0.0).cell == (4, 3)
    assert first_conflict(later, row_plan(2, 4), 0.0) is None


def test_the_fleet_state_respects_where_a_fish_not_heard_may_hold_and_widens_the_margin_round_a_bad_clock():
    fleet = FleetState({1: 1, 2: 2}, release_after_s=30.0)
    fleet.update_plan(row_plan(1, 4))
    held = silent_hold(row_plan(1, 4), 0.0, None, 1.0, GRID)
    fleet.set_held(1, held)
    assert fleet.plans_to_respect(2, 0.0) == [row_plan(1, 4), held]
    fleet.set_held(1, None)
    fleet.set_clock_slack(2, 1, 2.0)
    (widened,) = fleet.plans_to_respect(2, 0.0)
    assert widened.slack_s == 2.0 and fleet.plans_to_respect(1, 0.0) == []
    # fish 2 in (4, 5) from t = 8: clear of fish 1 (there over [5, 6]) by 2 s with margin 0, not with the slack
    mine = bus.Plan("f", 2, 1, 0.0, "planned", (0, 5), (4, 5), ((4, 5),), (8.0,))
    assert first_conflict(mine, row_plan(1, 4), 1.0) is None
    assert first_conflict(mine, widened, 1.0).cell == (4, 5)


def test_the_majority_says_which_clock_is_off():
    seen_by_2 = ClockOffsets()  # fish 2's clock is 2 s ahead: the others look 2 s behind to it
    for k in range(10):
        seen_by_2.add(1, stamp_s=10.0 + k - 2.0, arrival_s=10.0 + k)
        seen_by_2.add(3, stamp_s=10.0 + k - 2.0, arrival_s=10.0 + k + (0.4 if k in (1, 5) else 0.0))  # late twice
    assert seen_by_2.offsets() == {1: -2.0, 3: -2.0} and own_offset(seen_by_2.offsets()) == 2.0


def position(t_s: float, north_m: float, east_m: float) -> GlobalPosition:
    lat, lon = GRID.ne_to_latlon(north_m, east_m)
    return GlobalPosition(t_s, lat, lon, 2.0, 0.0, 90.0, 0.0, 0.8, 0.0)


def test_a_jump_is_ignored_until_it_comes_back_and_taken_when_it_stays():
    check = PositionCheck(GRID, speed_mps=0.8, log=logging.getLogger("test"))
    assert check.update(position(0.0, -5.5, 1.5), 0.0, 1.0)
    assert not check.update(position(0.25, -2.5, 5.5), 0.25, 1.0)  # 5 m in a quarter second
    assert check.suspect
    assert check.update(position(1.25, -5.5, 2.5), 1.25, 1.0)  # back: 1 m in 1.25 s
    assert not check.suspect
    # a jump that stays: 5 m is plausible after (5 - 1) / (1.5 * 0.8) = 3.3 s
    assert not check.update(position(2.0, -2.5, 6.5), 2.0, 1.0)
    assert not check.update(position(4.5, -2.5, 6.5), 4.5, 1.0)
    assert check.update(position(4.6, -2.5, 6.5), 4.6, 1.0)


def test_a_fish_that_loses_the_bus_near_another_holds_and_replans_only_when_it_is_back(tmp_path):
    from test_agent import Fish, kinds

    from companion.agent import events as ev
    from companion.agent.core import FishState

    f = Fish(tmp_path)  # fish 1 along row 0 from t = 0
    f.set_off()
    f.fleet.update_plan(row_plan(2, 2, t0=1_000_000.0))  # fish 2 along row 2: within reach
    assert f.run(f.handle(ev.BusCheck, {2: 100.0})) == []  # heard at mono 100 (t = 0)
    f.t, f.rc = 3.0, (0.5, 2.9)
    assert f.run(f.handle(ev.BusCheck, {2: 100.0})) == []  # 3.0 s: not more than bus_timeout_s
    f.t, f.rc = 3.1, (0.5, 3.0)
    done = f.run(f.handle(ev.BusCheck, {2: 100.0}))
    # the hold (where it is and the cell ahead it may coast into), the stop, the hold where it stopped
    assert kinds(done) == ["PublishPlan", "Stop", "PublishPlan", "PublishStatus"]
    assert [done[i].plan.cells for i in (0, 2)] == [((0, 2), (0, 4), (0, 3)), ((0, 2), (0, 3))]
    assert (done[2].plan.status, done[3].state) == ("holding", "bus_lost")
    f.t = 10.0
    assert kinds(f.run(f.handle(ev.ClockTick))) == []  # no replan while the bus is lost
    done = f.run(f.handle(ev.BusCheck, {2: 109.9}))  # heard again
    assert kinds(done) == ["PublishPlan", "PublishStatus"] and done[0].repeat
    assert f.core.state == FishState.HOLDING
    f.t = 12.4
    assert kinds(f.run(f.handle(ev.ClockTick))) == []  # listening 2.5 s for the others' plans first
    f.t = 12.6
    assert kinds(f.run(f.handle(ev.ClockTick)))[:1] == ["PlanRoute"]


def test_a_fish_that_loses_the_bus_with_nobody_within_reach_swims_on(tmp_path):
    from test_agent import Fish

    from companion.agent import events as ev

    f = Fish(tmp_path)
    f.set_off()
    f.fleet.update_plan(row_plan(2, 5, t0=1_000_000.0))  # five rows away
    f.t = 3.5
    assert f.run(f.handle(ev.BusCheck, {2: 100.0})) == []
