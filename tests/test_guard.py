"""The guard (companion.agent.guard): a fish about to come within 0.75 cells of another stops, whatever
the plans say, and a route does not set off into a fish next to it.

The fake-clock fish of test_agent: fish 2 swims east along row 2 at 0.8 m/s (0.8 cells/s);
its stop has taken no time yet, so it looks 1 s ahead. Fish 1's pose is put in as its companion
publishes it (velocity in m/s, north and east). The companion's guard thread asks `Guard.tripped`
and hands the fish's core `GuardTripped`; here the test does.
"""

import dataclasses
import math

import numpy as np
import pytest

from test_agent import T0, Fish, fish_2_after_fish_1, kinds

from companion.agent import events as ev
from companion.agent.executor import guard_round
from companion.agent.guard import closing
from companion.agent.core import FishState
from companion.bus import Plan
from companion.mavlink import MODE_AUTO, MODE_POSHOLD


def put_pose(f: Fish, fish: int, rc, vn_mps: float, ve_mps: float, age_s: float = 0.0) -> None:
    spec = f.cfg.grid
    lat, lon = spec.ne_to_latlon(-rc[0] * spec.cell_m, rc[1] * spec.cell_m)
    f.fleet.update_pose({"fish": fish, "row": int(rc[0]), "col": int(rc[1]), "lat": lat, "lon": lon,
                         "vn": vn_mps, "ve": ve_mps, "stamp": T0 + f.t - age_s})


def test_closest_approach_head_on_beside_and_apart_within_the_horizon():
    # fish 9 at the origin, moving east at 1 cell/s, against: fish 1 head-on 2 cells east (would meet at
    # 1 s: the horizon of 0.75 s ends half a cell apart), fish 2 a cell north coming west (passes a cell
    # off), fish 3 a cell west going west (apart: closest now, a cell)
    there = np.array([[0.0, 0.0], [0.0, 2.0], [-1.0, 1.0], [0.0, -1.0]])
    w = np.array([[0.0, 1.0], [0.0, -1.0], [0.0, -1.0], [0.0, -1.0]])
    ids = np.array([9, 1, 2, 3])
    assert closing(ids[:1], there[:1], w[:1], np.array([0.75]), ids, there, w) == [(1, 0.5, 0.75)]
    assert closing(ids[:1], there[:1], w[:1], np.array([0.6]), ids, there, w) == [None]  # 0.8 cells apart then
    assert closing(ids[:1], there[:1], w[:1], np.array([5.0]), ids[2:], there[2:], w[2:]) == [None]


def test_closing_checks_every_fish_at_once_against_all_but_itself():
    ids = np.array([1, 2, 3])
    there = np.array([[0.0, 0.0], [0.0, 1.5], [5.0, 5.0]])
    w = np.array([[0.0, 0.8], [0.0, -0.8], [0.0, 0.0]])
    # fish 1 and 2 head-on 1.5 cells apart; fish 3 far off, standing; fish 1 with a horizon too short
    found = closing(ids, there, w, np.array([0.4, 1.0, 1.0]), ids, there, w)
    assert found[0] is None  # at 0.4 s still 1.5 - 1.6 * 0.4 = 0.86 cells apart
    assert found[1] == (1, 0.0, pytest.approx(1.5 / 1.6))
    assert found[2] is None


def running_fish_2(tmp_path) -> Fish:
    f = fish_2_after_fish_1(tmp_path)
    f.t, f.rc = 1.25, (2.5, 1.5)  # on time: a cell from where it set off
    return f


def test_a_fish_swimming_head_on_at_another_stops_and_replans(tmp_path):
    f = running_fish_2(tmp_path)
    put_pose(f, 1, (2.5, 3.0), 0.0, -0.8)  # 1.5 cells ahead, coming west: they close 1.6 cells/s
    why = f.core.guard.tripped(f.view())
    done = f.run(f.handle(ev.GuardTripped, why))
    assert kinds(done) == ["Stop", "PublishPlan", "PublishStatus"]
    assert done[0].why == "fish 1 0.00 cells off in 0.9 s"
    assert done[1].plan.status == "holding"
    assert f.core.mem.replan.reason == "fish 1 0.00 cells off in 0.9 s"
    assert f.core.mem.replan.due == pytest.approx(101.25)
    assert f.core.guard.stops == 1
    assert f.run(f.handle(ev.GuardTripped, why)) == []  # told twice: stopped already
    f.velocity_ne = (0.0, 0.0)
    assert f.core.guard.tripped(f.view()) is None
    assert kinds(f.run(f.handle(ev.ClockTick)))[:1] == ["PlanRoute"]  # at the next tick, standing


def test_a_pose_sent_late_is_moved_on_to_now(tmp_path):
    f = running_fish_2(tmp_path)
    # sent 0.5 s ago 3.5 cells ahead, coming west: 3.1 cells ahead now, 1.5 cells at the horizon
    put_pose(f, 1, (2.5, 5.0), 0.0, -0.8, age_s=0.5)
    assert f.core.guard.tripped(f.view()) is None
    put_pose(f, 1, (2.5, 4.0), 0.0, -0.8, age_s=0.5)  # 2.1 cells now: 0.5 cells at the horizon
    assert f.core.guard.tripped(f.view()) == "fish 1 0.50 cells off in 1.0 s"


@pytest.mark.parametrize("rc, vn, ve", [
    ((3.5, 3.0), 0.0, -0.8),  # one row over, coming west: passes a cell off
    ((2.5, 0.5), 0.0, 0.4),  # behind, following slower
    ((2.5, 2.5), 0.0, 0.8),  # ahead, as fast the same way
    ((2.5, 4.0), 0.0, -0.8),  # head-on but 2.5 cells off: 0.9 cells apart when the horizon ends
])
def test_no_stop_for_a_fish_that_passes_clear_follows_or_is_not_reached_in_time(tmp_path, rc, vn, ve):
    f = running_fish_2(tmp_path)
    put_pose(f, 1, rc, vn, ve)
    assert f.core.guard.tripped(f.view()) is None


def test_a_fish_standing_still_does_not_stop_for_one_coming_at_it(tmp_path):
    f = running_fish_2(tmp_path)
    f.velocity_ne = (0.0, 0.0)
    put_pose(f, 1, (2.5, 2.5), 0.0, -0.8)
    assert f.core.guard.tripped(f.view()) is None


def test_a_pose_too_old_is_not_used(tmp_path):
    f = running_fish_2(tmp_path)
    put_pose(f, 1, (2.5, 2.5), 0.0, 0.0, age_s=3.5)
    assert f.core.guard.tripped(f.view()) is None
    put_pose(f, 1, (2.5, 2.5), 0.0, 0.0, age_s=2.5)
    assert f.core.guard.tripped(f.view()) == "fish 1 0.20 cells off in 1.0 s"  # a cell ahead, standing


def test_a_route_does_not_set_off_into_a_fish_next_to_it_and_is_planned_again(tmp_path):
    f = Fish(tmp_path, fish_id=2)
    f.rc, f.velocity_ne = (2.5, 0.5), (0.0, 0.0)
    assert f.set_off() == []
    f.fleet.update_plan(Plan("t", 1, 1, T0, "reached", (0, 9), (0, 9), ((0, 9),), (T0,)))
    put_pose(f, 1, (2.5, 2.0), 0.0, -0.8)  # 1.5 cells east of fish 2, on its way along row 2, coming west
    done = f.run(f.handle(ev.ClockTick))
    # not started; stopped, as a vehicle in AUTO sets off on a new mission as soon as it has it
    assert kinds(done) == ["PlanRoute", "Upload", "Stop"]
    assert f.core.mem.replan.reason == "not set off: its first leg comes within 0.00 cells of fish 1"
    assert f.core.mem.replan.due == pytest.approx(101.0)
    f.t = 1.0
    put_pose(f, 1, (0.5, 1.2), 0.0, 0.0)  # gone two rows north
    assert kinds(f.run(f.handle(ev.ClockTick)))[:4] == ["PlanRoute", "Upload", "PrepareStart", "StartMission"]
    assert math.isclose(f.core.guard.horizon_s(f.view()), 1.0)


def test_a_route_back_through_its_start_cells_centre_is_checked_on_to_the_next_waypoint(tmp_path):
    f = Fish(tmp_path, fish_id=2)
    f.rc, f.velocity_ne = (2.6, 0.5), (0.0, 0.0)  # standing a little south of its cell's centre
    f.t = 1.0
    put_pose(f, 1, (2.5, 1.5), 0.0, 0.0)  # a cell east, standing
    view = f.view()
    # to the centre it swims north, away from fish 1 (at most 1 s: the horizon, its start taking no time)
    assert f.core.guard.hold_start(view, [(2.5, 0.5)]) is None
    # and then east, into fish 1: 0.8 cells/s for the 1 s, from 1 cell off to (-0.08, 0.20)
    assert f.core.guard.hold_start(view, [(2.5, 0.5), (2.5, 5.5)]) == [
        ev.Stop("not set off: its first leg comes within 0.22 cells of fish 1", 0.0)]


def test_a_route_is_planned_off_the_cells_right_next_to_a_fish_standing_still(tmp_path):
    f = Fish(tmp_path, fish_id=2)
    f.rc, f.velocity_ne = (2.5, 0.5), (0.0, 0.0)
    assert f.set_off() == []
    f.fleet.update_plan(Plan("t", 1, 1, T0, "reached", (0, 9), (0, 9), ((0, 9),), (T0,)))
    put_pose(f, 1, (2.9, 3.5), 0.0, 0.0)  # standing near the south edge of [2, 3], on fish 2's row
    put_pose(f, 3, (2.5, 6.5), 0.0, -0.8)  # another coming along the row: its plan says where it goes
    done = f.run(f.handle(ev.ClockTick))
    assert kinds(done)[:5] == ["PlanRoute", "Upload", "PrepareStart", "StartMission", "PublishPlan"]
    # [2, 3]'s centre is 0.4 cells from fish 1, [3, 3]'s 0.6; [2, 2]'s and [2, 4]'s 1.08
    assert done[0].keep_off == {(2, 3), (3, 3)}
    track = done[4].plan.cells
    assert (2, 2) in track and (2, 3) not in track and (3, 3) not in track


def test_the_guard_watches_the_vehicle_that_swims_whatever_the_fish_state_or_its_mode_say(tmp_path):
    f = running_fish_2(tmp_path)
    put_pose(f, 1, (2.5, 3.0), 0.0, -0.8)
    f.run(f.handle(ev.GuardTripped, f.core.guard.tripped(f.view())))
    assert f.core.state == FishState.HOLDING and f.core.mem.stopped
    # a mission start is on its way: the vehicle swims before the acknowledgement comes
    f.mode = MODE_AUTO
    assert f.core.guard.tripped(f.view()) == "fish 1 0.00 cells off in 0.9 s"
    f.mode = MODE_POSHOLD  # the mode as the last HEARTBEAT said it, a second old: still swimming
    assert f.core.guard.tripped(f.view()) == "fish 1 0.00 cells off in 0.9 s"
    f.velocity_ne = (0.0, 0.0)
    assert f.core.guard.tripped(f.view()) is None


class _Watched:
    """What `guard_round` reads of an agent, and the brakes it asks for."""

    def __init__(self, fish, here, v, everyone, fleet_s=T0, leg=None):
        self.fish = type("F", (), {"id": fish})()
        self.view = type("V", (), {"clock_rate": 1.0, "fleet_s": fleet_s})()
        self.motion, self.braked = (here, np.array(v), 1.0), []
        self.asked_at = []  # the fleet times the round asked `others` for
        self.core = type("C", (), {"guard": type("G", (), {
            "others": staticmethod(lambda view, now=None: self.asked_at.append(now) or everyone),
            "next_leg": staticmethod(lambda view, here, v, horizon_s: leg)})()})()

    def watched(self, now):
        return self.view, self.motion

    def brake(self, why, now):
        self.braked.append(why)


def test_a_guard_round_that_comes_late_looks_as_much_farther_ahead():
    # two fish head-on 3 cells apart, closing 1.6 cells/s; each looks 1 s ahead, plus the time since the
    # round before: 0.1 s, 1.86 cells apart at the end; 1 s, they meet within it
    everyone = (np.array([1, 2]), np.array([[0.0, 0.0], [0.0, 3.0]]), np.array([[0.0, 0.8], [0.0, -0.8]]))
    for between_s, braked in ((0.1, []), (1.0, ["fish 2 0.00 cells off in 1.9 s"])):
        one = _Watched(1, (0.0, 0.0), (0.0, 0.8), everyone)
        two = _Watched(2, (0.0, 3.0), (0.0, -0.8), everyone)
        guard_round([one, two], between_s=between_s)
        assert one.braked == braked and len(two.braked) == len(braked)


def test_a_fish_whose_link_reads_behind_is_looked_at_from_where_it_is_by_now():
    # fish 3's link is a second behind the others' (its telemetry queued): its last position, (0, 0),
    # swimming east at 0.8 cells/s, is a second old, so it is at (0, 0.8) by now, 1.4 cells from fish 9
    # standing at (0, 2.2); within the horizon of 1.1 s it comes 0.52 cells near it. From (0, 0) it would
    # have looked 1.32 cells off, and swum on
    everyone = (np.array([1, 2, 3, 9]), np.array([[9.0, 0.0], [9.0, 9.0], [0.0, 0.8], [0.0, 2.2]]),
                np.array([[0.0, 0.8], [0.0, 0.8], [0.0, 0.8], [0.0, 0.0]]))
    one = _Watched(1, (9.0, 0.0), (0.0, 0.8), everyone)
    two = _Watched(2, (9.0, 9.0), (0.0, 0.8), everyone)
    three = _Watched(3, (0.0, 0.0), (0.0, 0.8), everyone, fleet_s=T0 - 1.0)
    guard_round([three, one, two], between_s=0.1)
    assert (one.braked, two.braked, three.braked) == ([], [], ["fish 9 0.52 cells off in 1.1 s"])
    assert three.asked_at == [T0]  # the others at the fleet's time, the median clock, not the first fish's
    three = _Watched(3, (0.0, 0.0), (0.0, 0.8), everyone)  # its link up to date: it is at (0, 0)
    guard_round([three, one, two], between_s=0.1)
    assert three.braked == []


def test_a_guard_round_checks_the_leg_after_a_turn_within_the_horizon():
    # fish 1 swims east at 0.8 cells/s and turns south at a waypoint 0.4 cells ahead (0.5 s); fish 9
    # stands a cell south of that waypoint: straight on, fish 1 passes it a cell off; after the
    # turn, 0.5 s on its 1 s horizon, it comes 0.6 cells near it
    everyone = (np.array([1, 9]), np.array([[0.0, 0.0], [1.0, 0.4]]), np.array([[0.0, 0.8], [0.0, 0.0]]))
    leg = (0.5, (0.0, 0.4), np.array([0.8, 0.0]))
    one = _Watched(1, (0.0, 0.0), (0.0, 0.8), everyone, leg=leg)
    guard_round([one], between_s=0.0)
    assert one.braked == ["fish 9 0.60 cells off in 1.0 s"]
    one = _Watched(1, (0.0, 0.0), (0.0, 0.8), everyone)  # no turn
    guard_round([one], between_s=0.0)
    assert one.braked == []


def test_the_next_leg_is_the_missions_after_the_item_the_vehicle_swims_to(tmp_path):
    f = running_fish_2(tmp_path)  # at (2.5, 1.5), swimming east at 0.8 cells/s
    route = f.core.mem.route
    # items: home, (2.5, 0.5) behind it, (2.5, 2.0) half a cell ahead, then south to (6.5, 2.0)
    f.core.mem.route = dataclasses.replace(route, items=((0.0, 0.0), (2.5, 0.5), (2.5, 2.0), (6.5, 2.0)))
    guard = f.core.guard
    f.mission_current = 2
    here, v, horizon_s = guard.under_way(f.view())
    t, item, way = guard.next_leg(f.view(), here, v, horizon_s)
    assert (t, item, tuple(way)) == (pytest.approx(0.625), (2.5, 2.0), (0.8, 0.0))  # rows count southwards
    put_pose(f, 1, (3.5, 2.0), 0.0, 0.0)  # standing a cell south of the turn: a cell off straight on
    assert f.core.guard.tripped(f.view()) == "fish 1 0.70 cells off in 1.0 s"
    f.mission_current = 1  # the item behind it: not swimming towards it
    assert guard.next_leg(f.view(), here, v, horizon_s) is None
    f.mission_current = 3  # the last item: no leg after it
    assert guard.next_leg(f.view(), here, v, horizon_s) is None
    f.mission_current = 2
    assert guard.next_leg(f.view(), here, v, 0.6) is None  # not there within the horizon
