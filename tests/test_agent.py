"""The fish agent's decision core (companion.agent) through its event interface, with a fake clock.

A 10 x 10 open grid of 1 m cells, fish 1 (first in priority) setting off from
[0, 0] for [0, 9] along row 0 at 0.8 m/s (1.25 s a cell), fish 2 from [2, 0] for [2, 9].
Every case drives the core with events carrying a `VehicleView` made here and
checks the actions it returns; nothing opens a socket or reads a clock.
"""

import dataclasses
import math

import numpy as np
import pytest

from companion import compact
from companion.agent import events as ev
from companion.agent.core import FishCore, FishState
from companion.agent.planning import plan_route
from companion.agent.replan import URGENT_REPLAN_FACTOR, ReplanScheduler
from companion.areas import Area
from companion.fence import fence_items
from companion.bus import Plan
from companion.config import load_fleet
from companion.fleet import FleetState
from companion.mavlink import MODE_AUTO, MODE_POSHOLD
from companion.mavlink.link import GlobalPosition, Heartbeat, Home, VehicleState
from companion.mavlink.mission import UploadResult
from companion.planner import plan_path

T0 = 1_000_000.0  # fleet clock at the start (the vehicle's UNIX time)

FLEET = """
fleet = "t"
[grid]
rows = 10
cols = 10
cell_m = 1.0
origin = [33.8, -118.4]
depth_m = 2.0
[planner]
algorithm = "astar"
[companion]
replan_debounce_s = 0.1
max_replans_per_min = 4
fence_poll_s = 0.0
[[fish]]
id = 1
connection = "tcp:127.0.0.1:1"
goal = [0, 9]
[[fish]]
id = 2
connection = "tcp:127.0.0.1:2"
goal = [2, 9]
"""


class Fish:
    """One core and the vehicle it decides for, on a fake clock (both clocks advance together)."""

    def __init__(self, tmp_path, fish_id=1, chart=None, fleet_toml=FLEET):
        path = tmp_path / "fleet.toml"
        path.write_text(fleet_toml)
        self.cfg = load_fleet(path)
        self.fleet = FleetState({f.id: f.priority for f in self.cfg.fish}, release_after_s=30.0)
        self.core = FishCore(self.cfg, self.cfg.fish[fish_id - 1], chart, self.fleet, seq=100)
        self.t = 0.0  # seconds since the start, on both clocks
        self.rc = (0.5, 0.5)
        self.armed, self.mode, self.lost = True, MODE_AUTO, False
        self.last_reached = None
        self.mission_current = None
        self.fence = ()  # the vehicle's geofence items
        self.mission_total = None  # MISSION_CURRENT.total
        self.velocity_ne = (0.0, 0.8)  # m/s

    def view(self) -> ev.VehicleView:
        spec = self.cfg.grid
        lat, lon = spec.ne_to_latlon(-self.rc[0] * spec.cell_m, self.rc[1] * spec.cell_m)
        st = VehicleState(
            sysid=1, heartbeat=Heartbeat(self.t, self.armed, 0, self.mode, 4, 12),
            position=GlobalPosition(self.t, lat, lon, 2.0, -2.0, 90.0, *self.velocity_ne, 0.0),
            heading_deg=90.0, home=Home(0.0, spec.origin_lat, spec.origin_lon, 0.0),
            mission_current=self.mission_current, mission_total=self.mission_total, last_reached=self.last_reached)
        return ev.VehicleView(100.0 + self.t, T0 + self.t, st, self.lost, 1.0)

    def handle(self, event_type, *args) -> list:
        return self.core.handle(event_type(self.view(), *args))

    def outcome(self, action):
        """What the executor would feed back for an action (the planner really runs)."""
        if isinstance(action, ev.PlanRoute):
            r = plan_route(self.core.world, action.start, action.goal, action.t0, action.respected,
                           self.cfg.planner.kwargs(), self.core.mem.sec_per_cell, self.core.mem.margin_s,
                           keep_off=action.keep_off)
            return ev.Planned(self.view(), action.start, r.result, r.round_moving)
        if isinstance(action, ev.Upload):
            return ev.Uploaded(self.view(), UploadResult(True, None, 0.01, 0))
        if isinstance(action, ev.PrepareStart):
            self.armed = True
            return ev.StartPrepared(self.view(), None)
        if isinstance(action, ev.StartMission):
            self.mode = MODE_AUTO
            return ev.MissionStarted(self.view(), None, action.set_auto)
        if isinstance(action, ev.Stop):
            self.mode = MODE_POSHOLD
            return ev.Stopped(self.view(), action, None)
        if isinstance(action, ev.DownloadFence):
            return ev.FenceDownloaded(self.view(), tuple(self.fence), None)
        if isinstance(action, ev.PublishPlan) and not action.repeat:
            self.fleet.update_plan(action.plan)
        return None

    def run(self, actions: list) -> list:
        """Carry out actions as the executor does (outcomes fed back at once); every action, in order."""
        done = []
        for a in actions:
            done.append(a)
            out = self.outcome(a)
            if out is not None:
                done += self.run(self.core.handle(out))
        return done

    def set_off(self) -> list:
        """Connect, plan the first route and start it (fish 2 once fish 1 has a plan)."""
        self.run(self.handle(ev.HeartbeatHeard))
        self.armed, self.mode = False, 0
        # disarmed: nothing to resume; the fence is read before the first plan
        assert kinds(self.run(self.handle(ev.PositionValid))) == ["DownloadFence"]
        return self.run(self.handle(ev.ClockTick))


def kinds(actions):
    return [type(a).__name__ for a in actions]


def took(f: Fish, plan_s: float, upload_s: float, start_s: float) -> None:
    """The fish's latest planning, upload and mission start took this long (wall s), and its replans
    set it off in their sum (no waits between the steps)."""
    f.core.mem.took.update(plan=plan_s, upload=upload_s, start=start_s)
    f.core.mem.set_off_took.clear()
    f.core.mem.set_off_took.append(plan_s + upload_s + start_s)


def test_the_first_plan_is_planned_uploaded_started_and_published(tmp_path):
    f = Fish(tmp_path)
    done = f.set_off()
    # the first AUTO on a link may be refused for a while (no position estimate): the route goes out
    # once it is accepted
    assert kinds(done) == ["PlanRoute", "Upload", "PrepareStart", "StartMission", "PublishPlan", "PublishStatus"]
    assert (done[2].arm, done[3].set_auto) == (True, True)
    plan = done[4].plan
    assert (plan.fish, plan.seq, plan.status, plan.goal) == (1, 101, "planned", (0, 9))
    assert [(w.row, w.col) for w in plan.waypoints] == [(0, 0), (0, 9)]
    # from the cell centre due east: ten cells, one every 1.25 s
    assert plan.cells == tuple((0, c) for c in range(10))
    assert plan.times == pytest.approx([T0 + 1.25 * c for c in range(10)])
    assert f.core.state == FishState.RUNNING and done[5].state == "running"
    assert f.fleet.latest_plan(1) == plan


@pytest.mark.parametrize("current, track_from", [(3, "where it is"), (1, "back through the first waypoint"),
                                                  (2, "via the second waypoint")])
def test_a_fish_that_passed_waypoints_before_the_start_was_acknowledged_publishes_its_track_on_from_there(
        tmp_path, current, track_from):
    chart = np.zeros((10, 10), bool)
    chart[0:8, 4] = True  # a wall: the route runs down round its end and up again
    f = Fish(tmp_path, chart=chart)
    f.run(f.handle(ev.HeartbeatHeard))
    f.armed, f.mode = False, 0
    f.run(f.handle(ev.PositionValid))
    (route,) = f.handle(ev.ClockTick)
    (upload,) = f.core.handle(f.outcome(route))
    (prepare,) = f.core.handle(f.outcome(upload))
    (start,) = f.core.handle(f.outcome(prepare))
    assert f.core.voyage.pending.waypoints == [(8, 3), (8, 5), (0, 9)]  # items 1, 2, 3
    # on a slow link the vehicle swam the mission for seconds before the last acknowledgement came:
    # it is now a quarter of the way from (8, 5) to (0, 9), item 3 current (1, 2: it says it is not)
    f.t, f.rc, f.mission_current = 20.0, (6.5, 6.5), current
    plan = next(a.plan for a in f.core.handle(f.outcome(start)) if isinstance(a, ev.PublishPlan))
    assert (plan.cells[0], plan.times[0], plan.cells[-1]) == ((6, 6), T0 + 20.0, (0, 9))
    assert ((8, 3) in plan.cells, (8, 5) in plan.cells) == {
        "where it is": (False, False), "back through the first waypoint": (True, True),
        "via the second waypoint": (False, True)}[track_from]
    if track_from == "via the second waypoint":  # back to (8, 5), 2.24 cells, then on as planned
        assert plan.times[-1] == pytest.approx(T0 + 20.0 + (math.sqrt(5) + 4 * math.sqrt(5)) * 1.25, abs=0.01)
    if track_from == "where it is":
        # the rest of the leg, 3/4 of 4 * sqrt(5) cells at 1.25 s a cell, from now; its waypoints as its stops
        assert plan.times[-1] == pytest.approx(T0 + 20.0 + 0.75 * 4 * math.sqrt(5) * 1.25, abs=0.01)
        assert [(w.row, w.col) for w in plan.waypoints] == [(6, 6), (0, 9)]
    assert compact.decode_plan(compact.encode_plan(plan), "t", 1, f.cfg.grid).cells == plan.cells


def test_an_obstacle_close_ahead_stops_the_fish_which_watches_before_it_replans(tmp_path):
    f = Fish(tmp_path)
    f.set_off()
    f.t, f.rc = 1.0, (0.5, 1.3)
    # 2.2 cells ahead: a replan, no stop
    assert f.run(f.handle(ev.ObstaclesHeard, {"fish": 2, "cells": [[0, 3]], "cleared": []})) == []
    assert (f.core.mem.replan.reason, f.core.mem.replan.due) == ("obstacle at [0, 2] near the path", 101.1)  # next to the track close ahead
    # 1.2 cells ahead: a stop first, and the replan brought forward
    stop, held, status = f.run(f.handle(ev.ObstaclesHeard, {"fish": 2, "cells": [[0, 2]], "cleared": []}))
    assert stop == ev.Stop("obstacle at [0, 2] close ahead", 1.5)
    # it publishes where it stands: a moving plan re-timed on while it waits would let others plan
    # into its cell
    assert (held.plan.status, held.plan.cells, held.plan.stamp) == ("holding", ((0, 0), (0, 1)), T0 + 1.0)
    assert f.core.state == FishState.HOLDING and status.detail == "stopped: obstacle at [0, 2] close ahead"
    assert f.core.mem.replan.due == 101.0
    assert f.core.mem.stopped and f.core.mem.observe_until == T0 + 2.5
    f.t = 2.0
    assert f.run(f.handle(ev.ClockTick)) == []  # still watching (1.5 s from the stop): no replan
    f.t = 2.6
    done = f.run(f.handle(ev.ClockTick))
    # the route goes out before AUTO sets the fish off
    assert kinds(done) == ["PlanRoute", "Upload", "PrepareStart", "PublishPlan", "StartMission", "PublishStatus"]
    assert done[0].start == (0, 1) and done[4].set_auto  # AUTO again after the stop
    assert done[3].plan.start == (0, 1) and not f.core.mem.stopped
    assert not {(0, 2), (0, 3)} & {(w.row, w.col) for w in done[3].plan.waypoints}


def test_an_obstacle_far_off_the_path_changes_nothing(tmp_path):
    f = Fish(tmp_path)
    f.set_off()
    assert f.run(f.handle(ev.ObstaclesHeard, {"fish": 2, "cells": [[8, 8]], "cleared": []})) == []
    assert f.core.mem.replan.due is None


def fish_2_after_fish_1(tmp_path) -> Fish:
    """Fish 2 at [2, 0] for [2, 9], set off once fish 1 (at its goal [0, 9]) has a plan."""
    f = Fish(tmp_path, fish_id=2)
    f.rc = (2.5, 0.5)
    assert f.set_off() == []  # fish 1 outranks it and has no plan yet: it waits
    f.fleet.update_plan(Plan("t", 1, 1, T0, "reached", (0, 9), (0, 9), ((0, 9),), (T0,)))
    assert kinds(f.run(f.handle(ev.ClockTick)))[:1] == ["PlanRoute"]
    return f


def test_a_fish_waits_for_each_fish_ahead_15_s_from_when_it_comes_first_in_line(tmp_path):
    four = FLEET + ('[[fish]]\nid = 3\nconnection = "tcp:127.0.0.1:3"\ngoal = [4, 9]\n'
                    '[[fish]]\nid = 4\nconnection = "tcp:127.0.0.1:4"\ngoal = [6, 9]\n')
    f = Fish(tmp_path, fish_id=4, fleet_toml=four)
    f.rc = (6.5, 0.5)
    for ahead in (1, 2, 3):
        f.fleet.set_alive(ahead, True)  # all up, none planned yet
    assert f.set_off() == []
    f.t = 10.0  # fish 1 gets going: fish 2 is first in line from now
    f.fleet.update_plan(Plan("t", 1, 1, T0 + 10.0, "reached", (0, 9), (0, 9), ((0, 9),), (T0 + 10.0,)))
    assert f.run(f.handle(ev.ClockTick)) == []
    f.t = 24.9
    assert f.run(f.handle(ev.ClockTick)) == []
    f.t = 25.0  # 15 s first in line: fish 2 is no longer waited for, fish 3 is, from now
    assert f.run(f.handle(ev.ClockTick)) == []
    f.t = 39.9
    assert f.run(f.handle(ev.ClockTick)) == []
    f.t = 40.0
    assert kinds(f.run(f.handle(ev.ClockTick)))[:1] == ["PlanRoute"]


@pytest.mark.parametrize("column, arrive_s, plans_now", [(0, 29.0, True), (0, 31.0, False), (1, 29.0, False)])
def test_a_fish_waiting_for_its_turn_plans_at_once_when_a_plan_comes_through_where_it_waits_soon(
        tmp_path, column, arrive_s, plans_now):
    three = FLEET + '[[fish]]\nid = 3\nconnection = "tcp:127.0.0.1:3"\ngoal = [4, 9]\n'
    f = Fish(tmp_path, fish_id=3, fleet_toml=three)
    f.rc = (4.5, 0.5)  # at the centre of [4, 0]: that cell is all it holds
    for ahead in (1, 2):
        f.fleet.set_alive(ahead, True)  # both up, fish 2 not planned yet
    assert f.set_off() == []
    # fish 1 comes down a column, through [4, 0] or next to it, arrive_s after the tick below (less
    # the margin it is checked with: 0.6 of 3 s)
    at4 = T0 + 1.0 + arrive_s + 1.8
    down = Plan("t", 1, 1, T0, "planned", (0, column), (9, column), tuple((r, column) for r in range(10)),
                tuple(at4 + 1.25 * (r - 4) for r in range(10)))
    f.fleet.update_plan(down)
    f.t = 1.0
    done = f.run(f.handle(ev.ClockTick))
    assert (kinds(done)[:1] == ["PlanRoute"]) is plans_now
    if plans_now:
        assert done[0].respected == (down,)


def test_a_conflict_with_a_higher_priority_plan_is_replanned_before_it_happens(tmp_path):
    f = fish_2_after_fish_1(tmp_path)
    assert f.core.plan.cells == tuple((2, c) for c in range(10))  # along row 2, 1.25 s a cell
    # fish 1 (it outranks fish 2) crosses row 2 at column 4 over [2.5, 3.75] s, fish 2 is there over
    # [5, 6.25] s: 1.25 s apart, closer than 0.6 of the 3 s margin
    crossing = Plan("t", 1, 7, T0, "planned", (0, 4), (9, 4), tuple((r, 4) for r in range(10)),
                    tuple(T0 + 1.25 * r for r in range(10)))
    f.fleet.update_plan(crossing)
    assert f.run(f.handle(ev.PlanHeard, crossing)) == []  # far enough ahead: no stop, a replan
    replan = f.core.mem.replan
    assert replan.reason == f"vertex conflict with fish 1 at [2, 4] t={T0 + 5.0:.1f}"
    assert replan.urgent_at == pytest.approx(T0 + 5.0 - 20.0)  # urgent 20 s before it happens
    f.t = 0.2
    done = f.run(f.handle(ev.ClockTick))
    assert kinds(done)[:1] == ["PlanRoute"] and done[0].respected == (crossing,)


def test_a_plan_heard_after_its_fish_replanned_again_is_checked_as_that_fish_plans_now(tmp_path):
    f = fish_2_after_fish_1(tmp_path)
    old = Plan("t", 1, 7, T0, "planned", (0, 9), (9, 9), tuple((r, 9) for r in range(10)),
               tuple(T0 + 1.25 * r for r in range(10)))  # clear of row 2 until fish 2 is at its goal
    crossing = dataclasses.replace(old, seq=8, start=(0, 4), goal=(9, 4), cells=tuple((r, 4) for r in range(10)))
    f.fleet.update_plan(old)
    f.fleet.update_plan(crossing)  # fish 1 replanned before fish 2 read its plan 7
    assert f.run(f.handle(ev.PlanHeard, old)) == []
    assert f.core.mem.replan.reason == f"vertex conflict with fish 1 at [2, 4] t={T0 + 5.0:.1f}"


def test_a_conflict_in_the_cells_the_fish_stands_in_does_not_make_it_replan_after_setting_off(tmp_path):
    f = fish_2_after_fish_1(tmp_path)
    f.core.mem.replan.due = None
    # fish 1 comes down column 0 into [2, 0], where fish 2 still is, and on down past it
    f.fleet.update_plan(Plan("t", 1, 7, T0, "planned", (0, 0), (9, 0), tuple((r, 0) for r in range(10)),
                             tuple(T0 + 1.25 * r for r in range(10))))
    f.core.voyage.replan_if_conflicting(f.view(), "set off")
    assert f.core.mem.replan.due is None


@pytest.mark.parametrize("upload_s, stops_first", [(0.05, False), (2.0, True)])
def test_a_fish_whose_replan_would_take_a_cell_of_swimming_stops_first_and_publishes_where_it_waits(
        tmp_path, upload_s, stops_first):
    f = fish_2_after_fish_1(tmp_path)
    f.core.mem.took["upload"] = upload_s  # the last upload's time; at 1.25 s a cell, 2 s is 1.6 cells
    crossing = Plan("t", 1, 7, T0, "planned", (0, 4), (9, 4), tuple((r, 4) for r in range(10)),
                    tuple(T0 + 1.25 * r for r in range(10)))
    f.fleet.update_plan(crossing)
    f.run(f.handle(ev.PlanHeard, crossing))
    f.t, f.rc = 0.2, (2.5, 0.75)
    done = f.core.handle(ev.ClockTick(f.view()))
    if not stops_first:
        assert kinds(done) == ["PlanRoute"] and f.core.state == FishState.RUNNING
        return
    assert kinds(done) == ["PublishPlan", "Stop", "PublishStatus", "PlanRoute"]  # the hold goes out first
    assert done[1].why.startswith("the last replan took 2.0 s (1.6 cells of swimming): stopping first")
    held = done[0].plan
    assert (held.status, held.start) == ("holding", (2, 0)) and (2, 0) in held.cells and (2, 1) in held.cells
    assert f.core.state == FishState.HOLDING
    # fish 1 changed its mind meanwhile (the A* planner of this test does not plan round plans)
    f.fleet.update_plan(Plan("t", 1, 8, T0, "reached", (0, 9), (0, 9), ((0, 9),), (T0,)))
    rest = f.run(done)  # planned, uploaded, started again from where it stands
    assert f.core.state == FishState.RUNNING and not f.core.mem.stopped
    assert [a.plan.status for a in rest if isinstance(a, ev.PublishPlan)] == ["holding", "planned"]


@pytest.mark.parametrize("upload_s, stops_took, react_s", [
    (0.3, [], 2.0),  # quick replans: debounce 0.1 + plan 0.2 + upload 0.3 + start 0.4, at clock rate 2
    (2.0, [], 1.0),  # slow ones stop first: debounce + the stop, taken as long as the start before any
    (2.0, [0.25], 0.7),
    (2.0, [1.2, 0.25, 0.1], 2.6),  # the longest of the last stops
    (2.0, [1.2, 0.1, 0.1, 0.1, 0.1, 0.1], 0.4),  # of the last five
])
def test_every_plan_says_how_long_the_fish_takes_to_change_course(tmp_path, upload_s, stops_took, react_s):
    f = Fish(tmp_path)
    f.set_off()
    took(f, 0.2, upload_s, 0.4)
    f.core.mem.stops_took.extend(stops_took)
    view = dataclasses.replace(f.view(), clock_rate=2.0)
    published = [a for a in f.core.voyage.stop_and_hold(view, "test", FishState.HOLDING) if isinstance(a, ev.PublishPlan)]
    assert [a.plan.react_s for a in published] == [react_s] and f.core.mem.plan.react_s == react_s


@pytest.mark.parametrize("stops_took, held", [([], {(0, 0), (0, 1)}),
                                               ([2.5, 0.2], {(0, 0), (0, 1), (0, 2), (0, 3)})])
def test_a_fish_told_to_stop_holds_the_cells_it_swims_until_the_stop_takes_effect(tmp_path, stops_took, held):
    f = Fish(tmp_path)
    f.set_off()  # along row 0, a cell every 1.25 s; its mission start took no time
    f.core.mem.stops_took.extend(stops_took)  # a stop took 2.5 s: two cells more, and one for the margin
    f.t, f.rc = 0.2, (0.5, 0.75)
    publish, stop = f.core.voyage.stop_and_hold(f.view(), "test", FishState.HOLDING)[:2]
    assert (type(stop), publish.plan.status, set(publish.plan.cells)) == (ev.Stop, "holding", held)


def replan_to_upload(f: Fish) -> tuple[ev.PlanRoute, ev.Upload]:
    """At 0.2 s, a replan of the fish: its route, and the upload of what the planner made of it."""
    f.t = 0.2
    f.core.mem.replan.request("test", f.view().mono_s, delay_s=0.0)
    route = f.core.handle(ev.ClockTick(f.view()))[-1]
    (upload,) = f.core.handle(f.outcome(route))
    return route, upload


def test_a_fish_that_stopped_on_the_new_way_during_the_upload_keeps_the_fish_from_starting(tmp_path):
    f = fish_2_after_fish_1(tmp_path)
    _, upload = replan_to_upload(f)
    # fish 1 stops right on the new way while the upload runs
    f.fleet.update_plan(Plan("t", 1, 9, T0, "holding", (2, 2), (0, 9), ((2, 2),), (T0,)))
    f.t = 2.0
    done = f.core.handle(f.outcome(upload))
    assert kinds(done) == ["Stop"] and done[0].why.startswith("after the upload, the first leg runs into vertex "
                                                              "conflict with fish 1 at [2, 2]")
    assert f.core.mem.replan.reason.startswith("after the upload") and f.core.mem.replan.urgent_at == -math.inf


def test_after_a_slow_upload_the_first_leg_is_checked_from_now_not_at_its_planned_times(tmp_path):
    # the colony plans in time round fish 1's route (A* does not): the route's cells carry their times
    f = Fish(tmp_path, fish_id=2, fleet_toml=FLEET.replace('algorithm = "astar"', 'algorithm = "aco"\nseed = 1'))
    f.rc = (2.5, 0.5)
    assert f.set_off() == []
    f.fleet.update_plan(Plan("t", 1, 1, T0, "planned", (8, 0), (8, 9), tuple((8, c) for c in range(10)),
                             tuple(T0 + 1.25 * c for c in range(10))))
    f.run(f.handle(ev.ClockTick))
    f.run(f.core.voyage.stop_and_hold(f.view(), "test", FishState.HOLDING))
    _, upload = replan_to_upload(f)
    result = f.core.voyage.pending.result
    assert result.times[0] < T0 + 2.0  # to set off within a second or two
    # the upload takes 20 s; fish 1 stops on the new way at 19 s, long after the route was to pass there
    f.t = 20.0
    step = result.cells[1]
    f.fleet.update_plan(Plan("t", 1, 9, T0 + 19.0, "holding", step, (8, 9), (step,), (T0 + 19.0,)))
    assert f.core.handle(f.outcome(upload)) == []  # stopped: it waits, and replans
    assert f.core.mem.replan.reason.startswith(f"after the upload, the first leg runs into vertex conflict with fish 1 "
                                               f"at {list(step)}")


def stopped_and_uploaded(tmp_path) -> tuple[Fish, ev.PrepareStart]:
    """Fish 2 set off once (AUTO accepted on its link), stopped, replanned: its start's first step."""
    f = fish_2_after_fish_1(tmp_path)
    f.run(f.core.voyage.stop_and_hold(f.view(), "test", FishState.HOLDING))
    assert f.core.mem.stopped
    _, upload = replan_to_upload(f)
    (prepare,) = f.core.handle(f.outcome(upload))  # the first leg is clear at the upload's end
    return f, prepare


def test_a_stopped_fish_checks_its_first_leg_again_right_before_auto_sets_it_off(tmp_path):
    f, prepare = stopped_and_uploaded(tmp_path)
    # fish 1 stops on the new way while item 1 is made current
    f.fleet.update_plan(Plan("t", 1, 9, T0, "holding", (2, 2), (0, 9), ((2, 2),), (T0,)))
    assert f.core.handle(f.outcome(prepare)) == []  # no AUTO: it stays where it stopped
    assert f.core.mem.replan.reason.startswith("after the upload, the first leg runs into vertex conflict with fish 1 "
                                               "at [2, 2]")
    assert f.fleet.latest_plan(2).status == "holding"


def test_a_stopped_fish_announces_its_route_before_auto_and_holds_again_when_auto_fails(tmp_path):
    f, prepare = stopped_and_uploaded(tmp_path)
    announce, start = f.core.handle(f.outcome(prepare))
    assert (type(announce), announce.plan.status, start.set_auto) == (ev.PublishPlan, "planned", True)
    assert f.core.plan == announce.plan  # the fleet hears of the route before the fish moves
    done = f.run(f.core.handle(ev.MissionStarted(f.view(), "DO_SET_MODE refused: FAILED", False, "AUTO")))
    (held,) = [a.plan for a in done if isinstance(a, ev.PublishPlan)]
    assert (held.status, held.cells, held.seq) == ("holding", ((2, 0),), announce.plan.seq + 1)
    assert f.core.mem.stopped and f.core.mem.replan.reason == "mission start failed"


def test_after_the_upload_a_plan_the_route_was_made_round_does_not_keep_the_fish_from_starting(tmp_path):
    f = fish_2_after_fish_1(tmp_path)
    crossing = Plan("t", 1, 7, T0, "planned", (0, 4), (9, 4), tuple((r, 4) for r in range(10)),
                    tuple(T0 + 1.25 * r for r in range(10)))
    f.fleet.update_plan(crossing)
    route, upload = replan_to_upload(f)  # this test's A* runs into the crossing anyway
    assert route.respected == (crossing,)
    f.t = 0.4
    assert kinds(f.core.handle(f.outcome(upload))) == ["PrepareStart"]  # the check after setting off replans


def test_a_fish_that_stops_farther_on_than_the_cells_it_held_holds_where_it_really_stopped(tmp_path):
    f = fish_2_after_fish_1(tmp_path)
    f.t, f.rc = 0.2, (2.5, 0.5)
    held, stop = f.core.voyage.stop_and_hold(f.view(), "the bus is lost", FishState.BUS_LOST)[:2]
    assert held.plan.cells == ((2, 1), (2, 0))  # and the next cell, which it may coast into
    f.rc = (2.5, 2.5)  # the mode change took a second on a slow link: it stopped two cells on
    done = f.core.handle(ev.Stopped(f.view(), stop, None))
    assert [(a.plan.status, a.plan.cells, a.plan.seq > held.plan.seq) for a in done] == [("holding", ((2, 2),), True)]
    assert f.core.handle(ev.Stopped(f.view(), stop, None)) == []  # where it holds now: nothing more


def test_a_fish_that_stops_short_of_the_cells_it_held_ahead_holds_only_where_it_stopped(tmp_path):
    f = fish_2_after_fish_1(tmp_path)
    f.core.mem.stops_took.append(2.0)  # a slow link: it holds the cells it may coast through
    f.t, f.rc = 0.2, (2.5, 0.5)
    held, stop = f.core.voyage.stop_and_hold(f.view(), "the bus is lost", FishState.BUS_LOST)[:2]
    assert held.plan.cells == ((2, 1), (2, 2), (2, 0))  # 2 s and a cell: 2.6 cells of travel
    done = f.core.handle(ev.Stopped(f.view(), stop, None))  # this mode change went through at once
    assert [(a.plan.status, a.plan.cells) for a in done] == [("holding", ((2, 0),))]


def test_the_fleet_check_finds_a_conflict_no_message_announced(tmp_path):
    f = fish_2_after_fish_1(tmp_path)
    f.t = 0.5
    assert kinds(f.run(f.handle(ev.PeriodicTick))) == ["PublishPose"]  # the fleet checked: all clear
    assert f.core.mem.replan.reason == "start"  # the last replan asked for: the first plan
    # fish 1's crossing plan gets into the fleet state unheard by fish 2 (as when only the time makes a
    # plan bind): the check every 2 s finds it
    crossing = Plan("t", 1, 7, T0, "planned", (0, 4), (9, 4), tuple((r, 4) for r in range(10)),
                    tuple(T0 + 1.25 * r for r in range(10)))
    f.fleet.update_plan(crossing)
    f.t = 2.4
    f.run(f.handle(ev.PeriodicTick))
    assert f.core.mem.replan.reason == "start"  # 1.9 s since the last check
    f.t = 2.6
    f.run(f.handle(ev.PeriodicTick))
    assert f.core.mem.replan.reason == f"vertex conflict with fish 1 at [2, 4] t={T0 + 5.0:.1f}"


def test_a_fish_that_stopped_right_ahead_stops_this_one_at_once(tmp_path):
    f = fish_2_after_fish_1(tmp_path)
    f.t, f.rc = 0.1, (2.5, 0.6)
    stuck = Plan("t", 1, 7, T0, "no_path", (2, 1), (9, 4), ((2, 1),), (T0,))
    f.fleet.update_plan(stuck)
    done = f.run(f.handle(ev.PlanHeard, stuck))
    # fish 2 enters [2, 1] 1.25 s after setting off, 1.15 s from now
    assert kinds(done) == ["Stop", "PublishPlan", "PublishStatus"]
    assert done[0] == ev.Stop("fish 1 no_path at [2, 1], 1.2 s ahead", 0.0)
    assert (done[1].plan.status, done[1].plan.cells) == ("holding", ((2, 0),))
    assert f.core.mem.replan.due == pytest.approx(100.1) and f.core.mem.replan.urgent_at == -math.inf


def test_a_fish_that_stopped_in_this_ones_cell_does_not_stop_it_from_swimming_out(tmp_path):
    f = fish_2_after_fish_1(tmp_path)
    f.t, f.rc = 0.1, (2.5, 0.6)
    # fish 1 stopped in [2, 0] too: stopping there as well, each would replan round the other's hold
    # and stop again, a few times a second
    here = Plan("t", 1, 7, T0, "holding", (2, 0), (9, 4), ((2, 0),), (T0,))
    f.fleet.update_plan(here)
    assert f.run(f.handle(ev.PlanHeard, here)) == [] and f.core.state == FishState.RUNNING
    # one cell on, its hold is in the way again
    ahead = Plan("t", 1, 8, T0, "holding", (2, 1), (9, 4), ((2, 0), (2, 1)), (T0, T0))
    f.fleet.update_plan(ahead)
    assert kinds(f.run(f.handle(ev.PlanHeard, ahead))) == ["Stop", "PublishPlan", "PublishStatus"]


def test_while_its_replan_is_under_way_a_fish_stops_for_a_fish_in_its_way_and_replans_round_it_after(tmp_path):
    f = fish_2_after_fish_1(tmp_path)
    f.core.mem.replan.request("off path", f.view().mono_s, delay_s=0.0)
    f.t = 0.05
    (route,) = f.handle(ev.ClockTick)  # planned and uploaded on a thread of their own meanwhile
    assert isinstance(route, ev.PlanRoute) and f.core.voyage.working == "planning"
    f.t, f.rc = 0.1, (2.5, 0.6)
    stuck = Plan("t", 1, 7, T0, "no_path", (2, 1), (9, 4), ((2, 1),), (T0,))
    f.fleet.update_plan(stuck)
    done = f.run(f.handle(ev.PlanHeard, stuck))
    assert kinds(done) == ["Stop", "PublishPlan", "PublishStatus"]  # at once, on the route it swims
    f.t = 0.2
    assert f.handle(ev.ClockTick) == []  # the replan asked for waits for the one under way
    (upload,) = f.core.handle(f.outcome(route))
    assert f.core.voyage.working == "uploading"
    # the new route was planned without fish 1's hold and runs into it: the stopped fish does not start
    assert f.core.handle(f.outcome(upload)) == []
    assert f.core.voyage.working is None
    assert f.core.mem.replan.reason == f"vertex conflict with fish 1 at [2, 1] t={T0 + 1.2:.1f}"  # the stop's, joined
    done = f.handle(ev.ClockTick)
    assert kinds(done) == ["PlanRoute"] and stuck in done[0].respected


def test_while_its_replan_is_under_way_a_fish_stops_at_the_tick_it_comes_near_a_still_fish_ahead(tmp_path):
    f = fish_2_after_fish_1(tmp_path)  # swimming east along row 2 at 0.8 cells/s
    stuck = Plan("t", 1, 7, T0, "no_path", (2, 6), (9, 4), ((2, 6),), (T0,))
    f.fleet.update_plan(stuck)
    f.core.mem.last["fleet"] = f.view().mono_s  # the fleet check every 2 s has just been
    assert f.run(f.handle(ev.PlanHeard, stuck)) == []  # 5.5 cells ahead: a replan, no stop yet
    f.t = 0.25
    (route,) = f.handle(ev.ClockTick)
    assert isinstance(route, ev.PlanRoute) and f.core.voyage.working == "planning"
    f.t, f.rc = 1.0, (2.5, 1.3)  # the planning takes long; 4.7 cells ahead: still nothing
    assert kinds(f.run(f.handle(ev.PeriodicTick))) == ["PublishPose"]
    f.t, f.rc = 5.1, (2.5, 4.6)  # its plan enters [2, 6] in 2.4 s, under 2 cells of swimming; and the
    # fleet check every 2 s has just been
    f.core.mem.last["fleet"] = f.view().mono_s - 0.1
    done = f.run(f.handle(ev.PeriodicTick))
    # (after the 2 s repeat of its plan) stopped, its hold published
    assert kinds(done) == ["PublishPlan", "Stop", "PublishPlan", "PublishStatus", "PublishStatus", "PublishPose"]
    assert done[1].why == "fish 1 no_path at [2, 6], 2.4 s ahead" and done[2].plan.status == "holding"


def test_a_replan_is_timed_from_when_the_fish_is_expected_to_set_off_and_published_from_when_it_does(tmp_path):
    f = fish_2_after_fish_1(tmp_path)
    took(f, 0.3, 1.0, 0.2)  # 1.5 s from planning to setting off
    f.core.mem.replan.request("off path", f.view().mono_s, delay_s=0.0)
    f.t = 0.05
    route = next(a for a in f.run(f.handle(ev.ClockTick)) if isinstance(a, ev.PlanRoute))
    assert route.t0 == pytest.approx(T0 + 0.05 + 1.5)
    # it sets off at once here, 1.5 s sooner than expected: published from now, not from then
    done = f.run(f.core.handle(f.outcome(route)))
    plan = next(a.plan for a in done if isinstance(a, ev.PublishPlan) and a.plan.moving)
    assert plan.times[0] == pytest.approx(T0 + 0.05, abs=0.01)


def test_a_replan_is_timed_by_how_long_the_last_ones_took_to_set_the_fish_off_waits_included(tmp_path):
    f = fish_2_after_fish_1(tmp_path)
    for wait_s in (0.9, 2.0):
        f.core.mem.replan.request("off path", f.view().mono_s, delay_s=0.0)
        (route,) = f.handle(ev.ClockTick)
        planned = f.outcome(route)  # planning itself takes milliseconds ...
        f.t += wait_s  # ... and its outcome, the upload's and the start's wait for the fish's ticks
        f.run(f.core.handle(dataclasses.replace(planned, view=f.view())))
        assert f.core.state == FishState.RUNNING
    assert list(f.core.mem.set_off_took) == pytest.approx([0.0, 0.9, 2.0])  # the first: fish 2's first route
    f.core.mem.replan.request("off path", f.view().mono_s, delay_s=0.0)
    (route,) = f.handle(ev.ClockTick)
    assert route.t0 == pytest.approx(T0 + f.t + 0.9)  # their median, not the steps' 0.01 s


def test_what_was_asked_about_the_route_left_is_dropped_when_the_new_one_sets_off(tmp_path):
    f = fish_2_after_fish_1(tmp_path)
    f.core.mem.replan.request("off path", f.view().mono_s, delay_s=0.0)
    f.t = 0.05
    (route,) = f.handle(ev.ClockTick)
    f.core.mem.replan.request("off path by 1.2 m at [2, 0]", f.view().mono_s)  # of the route it swims
    assert f.core.mem.replan.due is not None
    done = f.run(f.core.handle(f.outcome(route)))
    assert kinds(done)[:4] == ["Upload", "PrepareStart", "PublishPlan", "StartMission"]
    assert f.core.mem.replan.due is None and f.core.voyage.working is None


@pytest.mark.parametrize("there, stops", [((2.5, 1.4), True), ((2.85, 1.6), True), ((2.5, 0.4), False)])
def test_a_fish_in_the_cells_of_anothers_hold_stops_only_when_it_swims_on_at_that_fish(tmp_path, there, stops):
    f = fish_2_after_fish_1(tmp_path)
    f.t, f.rc = 0.1, (2.5, 0.9)  # swimming east along row 2, 0.35 cells from [2, 1]
    spec = f.cfg.grid
    lat, lon = spec.ne_to_latlon(-there[0], there[1])
    # fish 1 stopped in [2, 1] ahead of fish 2, on its line or beside it, or in [2, 0] behind it; its
    # hold is read late, when fish 2 is in its cells already
    held = Plan("t", 1, 7, T0, "holding", (int(there[0]), int(there[1])), (9, 4),
                ((int(there[0]), int(there[1])),), (T0,))
    f.fleet.update_pose({"fish": 1, "row": held.start[0], "col": held.start[1], "lat": lat, "lon": lon})
    f.fleet.update_plan(held)
    done = kinds(f.run(f.handle(ev.PlanHeard, held)))
    assert done == (["Stop", "PublishPlan", "PublishStatus"] if stops else [])


@pytest.mark.parametrize("steps, stops", [((0.5, 1.0, 0.5), True), ((0.1, 0.1, 0.1), False)])
def test_a_moving_fish_in_the_way_sooner_than_a_new_course_stops_this_one_first(tmp_path, steps, stops):
    f = fish_2_after_fish_1(tmp_path)
    took(f, *steps)
    f.t, f.rc = 0.1, (2.5, 0.6)
    # fish 1 (it outranks fish 2) comes down column 2 and is in [2, 2] over [0, 1.25] s; fish 2 enters
    # it at 2.5 s, closer than 0.6 of the 3 s margin: 2.4 s from now. A new course takes the debounce,
    # planning, upload and start, and a cell (1.25 s) more: 3.35 s on a loaded machine, 1.65 s on a quiet one
    crossing = Plan("t", 1, 7, T0, "planned", (0, 2), (9, 2), tuple((r, 2) for r in range(10)),
                    tuple(T0 - 2.5 + 1.25 * r for r in range(10)))
    f.fleet.update_plan(crossing)
    done = f.run(f.handle(ev.PlanHeard, crossing))
    if not stops:
        assert done == [] and f.core.mem.replan.reason == f"vertex conflict with fish 1 at [2, 2] t={T0 + 2.5:.1f}"
        return
    assert kinds(done) == ["Stop", "PublishPlan", "PublishStatus"]
    assert done[0].why == "fish 1 planned at [2, 2], 2.4 s ahead"
    assert done[1].plan.status == "holding"
    assert f.core.mem.replan.due == pytest.approx(100.1) and f.core.mem.replan.urgent_at == -math.inf


@pytest.mark.parametrize("col, at_s, status, replans", [
    (6, 8.0, "planned", True),  # a conflict 8 s ahead: within the time a new course takes and 12 s more
    (9, 30.0, "planned", False),  # 30 s ahead, with a moving fish: it will likely have planned again by then
    (9, 30.0, "holding", True),  # with a fish that stands there: it will not go away
])
def test_a_conflict_with_a_moving_fish_far_ahead_is_left_for_a_later_check(tmp_path, col, at_s, status, replans):
    f = fish_2_after_fish_1(tmp_path)  # along row 2, at [2, 6] 7.5 s from now, at its goal [2, 9] from 11.25 s
    cells = tuple((r, col) for r in range(10)) if status == "planned" else ((2, col),)
    times = tuple(T0 + at_s + 1.25 * (r - 2) for r in range(10)) if status == "planned" else (T0 + at_s,)
    other = Plan("t", 1, 7, T0, status, cells[0], cells[-1], cells, times)
    f.fleet.update_plan(other)
    assert f.run(f.handle(ev.PlanHeard, other)) == []
    assert f.core.mem.replan.due is not None if replans else f.core.mem.replan.due is None
    if replans:
        assert f.core.mem.replan.reason.startswith(f"vertex conflict with fish 1 at [2, {col}]")


@pytest.mark.parametrize("took_s, cells", [(0.0, 5), (2.5, 7)])
def test_a_replan_keeps_clear_of_what_lower_fish_swim_until_they_can_hear_of_it(tmp_path, took_s, cells):
    f = Fish(tmp_path)
    f.set_off()
    took(f, took_s / 2, took_s / 2, 0.0)
    # fish 2 (lower) swims down column 5 a cell every 1.25 s, and needs 2.5 s to react to a plan
    below = Plan("t", 2, 7, T0, "planned", (0, 5), (9, 5), tuple((r, 5) for r in range(10)),
                 tuple(T0 + 1.25 * r for r in range(10)), react_s=2.5)
    f.fleet.update_plan(below)
    f.core.mem.replan.request("test", f.view().mono_s, delay_s=0.0)
    plan_route = next(a for a in f.core.handle(ev.ClockTick(f.view())) if isinstance(a, ev.PlanRoute))
    (bound,) = [p for p in plan_route.respected if p.fish == 2]
    # bound until 2 cells (2.5 s) and its 2.5 s past when this fish's new plan is out: the debounce
    # (0.1 s) and as long as planning, upload and start took last
    assert len(bound.cells) == cells and bound.until == pytest.approx(T0 + 1.25 * cells)


def test_how_late_a_fish_hears_plans_is_part_of_its_reaction_time(tmp_path):
    f = Fish(tmp_path)
    f.set_off()
    took(f, 0.2, 0.3, 0.4)
    for age in (0.5, 1.5, 0.2, 3.0, 12.0, -1.0):  # 12 s and -1 s are clocks that disagree: left out
        heard = Plan("t", 2, 7, T0 + f.t - age, "planned", (2, 0), (2, 9), ((2, 0),), (T0,))
        f.run(f.core.handle(ev.PlanHeard(f.view(), heard, fresh=True)))
    f.run(f.core.handle(ev.PlanHeard(f.view(), dataclasses.replace(heard, stamp=T0 - 5.0))))  # not heard now
    assert list(f.core.mem.heard_late) == pytest.approx([0.5, 1.5, 0.2, 3.0])
    # the 90th percentile of those, then the debounce, planning, upload and start
    assert f.core.mem.react_s(1.0) == pytest.approx(1.5 + 0.1 + 0.2 + 0.3 + 0.4)


@pytest.mark.parametrize("start_s, starts", [(0.0, True), (1.0, False)])
def test_a_fish_that_will_have_swum_off_the_clear_way_by_the_time_it_starts_stops_and_replans(tmp_path, start_s,
                                                                                                starts):
    chart = np.zeros((10, 10), bool)
    chart[1, 2] = True  # below row 0, along which the fish plans
    f = Fish(tmp_path, chart=chart)
    f.set_off()
    f.core.mem.took["start"] = start_s
    f.velocity_ne = (-0.8, 0.8)  # drifting south-east: in a second it is at (1.3, 1.3) ...
    route, upload = replan_to_upload(f)
    assert [tuple(w) for w in f.core.voyage.pending.waypoints] == [(0, 9)]
    done = f.core.handle(f.outcome(upload))
    if starts:  # ... but a start that takes no time sets off from (0.5, 0.5), in the clear
        assert kinds(done) == ["PrepareStart"]
        return
    # ... from where the line to [0, 9] crosses [1, 2]
    assert done == [ev.Stop("moved during the upload: the way to the first waypoint is no longer clear", 0.0)]
    assert (f.core.mem.replan.reason, f.core.mem.replan.urgent_at) == ("moved during the upload", -math.inf)


def test_a_moving_fish_whose_upload_runs_long_stops_before_the_way_to_its_first_waypoint_closes(tmp_path):
    chart = np.zeros((10, 10), bool)
    chart[1, 2] = True  # below row 0, along which the fish plans
    f = Fish(tmp_path, chart=chart)
    f.set_off()
    f.velocity_ne = (-0.8, 0.8)  # drifting south-east
    replan_to_upload(f)
    assert [tuple(w) for w in f.core.voyage.pending.waypoints] == [(0, 9)] and f.core.voyage.working == "uploading"
    f.core.mem.stops_took.append(0.25)  # a stop takes 0.25 s: 0.2 cells south-east on
    # from (0.7, 0.7) the line to [0, 9] (a band 0.25 cells either side) passes above [1, 2]
    assert f.run(f.handle(ev.ClockTick)) == []
    f.t, f.rc = 0.4, (0.66, 0.66)  # clear from here, but from (0.86, 0.86) its band touches [1, 2]
    done = f.run(f.handle(ev.ClockTick))
    assert kinds(done) == ["PublishPlan", "Stop", "PublishStatus"]
    assert done[1].why.startswith("the upload runs long") and done[0].plan.status == "holding"
    # its cell, the two within 0.35 cells of it, and the next cell of its track, which it may coast into
    assert sorted(done[0].plan.cells) == [(0, 0), (0, 1), (1, 0)]
    assert f.core.state == FishState.HOLDING and f.core.mem.stopped


@pytest.mark.parametrize("upload_s, rocks, goes", [(0.0, [(1, 2)], "straight on"),
                                                   (1.0, [(1, 2)], "back through its cell's centre"),
                                                   (1.0, [(1, 2), (1, 1)], "nowhere before it stops")])
def test_a_fish_in_auto_gets_a_mission_whose_first_leg_is_clear_from_where_the_upload_ends(tmp_path, upload_s, rocks,
                                                                                            goes):
    chart = np.zeros((10, 10), bool)
    for rock in rocks:
        chart[rock] = True  # below row 0, along which the fish plans
    f = Fish(tmp_path, chart=chart)
    f.set_off()
    f.core.mem.took["upload"] = upload_s
    f.velocity_ne = (-0.8, 0.8)  # drifting south-east: a second on, at (1.3, 1.3)
    f.t = 0.2
    f.core.mem.replan.request("test", f.view().mono_s, delay_s=0.0)
    route = f.core.handle(ev.ClockTick(f.view()))[-1]
    done = f.core.handle(f.outcome(route))
    # the vehicle swims the new mission's first item as soon as the upload ends: from (1.3, 1.3) the
    # line to [0, 9] crosses [1, 2]; the way back to [0, 0]'s centre is clear, unless [1, 1] is a rock too
    assert [tuple(w) for w in f.core.voyage.pending.waypoints] == (
        [(0, 9)] if goes == "straight on" else [(0, 0), (0, 9)])
    assert kinds(done) == (["Stop", "Upload"] if goes == "nowhere before it stops" else ["Upload"])


def test_a_stopped_fish_by_a_wall_sets_off_back_to_its_cell_centre(tmp_path):
    chart = np.zeros((10, 10), bool)
    chart[1, :9] = True  # a wall under row 0, but for the gap at [1, 9]
    f = Fish(tmp_path, chart=chart)
    f.set_off()
    f.core.mem.stopped = True  # held (POSHOLD) near the bottom right corner of [0, 4], 0.1 from the wall
    f.velocity_ne = (0.0, 0.0)
    f.rc = (0.9, 4.8)
    f.core.mem.took["start"] = 1.0
    route, upload = replan_to_upload(f)
    # the mission goes back through the centre of [0, 4] (a band round the straight way east would
    # touch the wall from there), and the fish is in that cell: it sets off, it does not stop and
    # replan the same plan again and again
    assert f.core.voyage.pending.via_start and tuple(f.core.voyage.pending.waypoints[0]) == (0, 4)
    assert kinds(f.core.handle(f.outcome(upload))) == ["PrepareStart"]


def test_link_lost_and_back(tmp_path):
    f = Fish(tmp_path)
    f.set_off()
    f.t, f.lost = 1.0, True
    done = f.run(f.handle(ev.LinkCheck))
    assert [(a.state, a.detail) for a in done] == [("lost", "link lost: vehicle silent")]
    assert f.core.lost
    f.t, f.lost = 5.0, False
    done = f.run(f.handle(ev.LinkCheck))
    assert [(a.state, a.detail) for a in done] == [("running", "link back")]
    assert (f.core.mem.replan.reason, f.core.mem.replan.urgent_at) == ("link back", -math.inf)


def test_no_path_holds_the_fish_and_publishes_where_it_stands(tmp_path):
    f = Fish(tmp_path)
    f.run(f.handle(ev.HeartbeatHeard))
    f.armed = False
    f.run(f.handle(ev.PositionValid))
    f.rc = (0.9, 0.5)  # near the bottom of its cell
    (route,) = f.handle(ev.ClockTick)
    grid = f.core.world.blocked.copy()
    grid[:, 5] = True  # a wall across the water
    no_path = plan_path(grid, (0, 0), (0, 9), algorithm="astar")
    done = f.run(f.core.handle(ev.Planned(f.view(), route.start, no_path, True)))
    assert kinds(done) == ["PublishPlan", "Stop", "PublishStatus"]
    assert done[1] == ev.Stop("no path to goal", None)
    held = done[0].plan
    assert (held.status, held.cells, held.times) == ("no_path", ((1, 0), (0, 0)), (T0, T0))
    assert f.core.state == FishState.HOLDING and f.core.mem.stopped
    assert f.core.mem.observe_until == 0.0  # a holding fish replans when the map changes, not after a watch


def test_a_fish_at_its_goal_with_the_last_item_reached_publishes_reached(tmp_path):
    f = Fish(tmp_path)
    f.set_off()
    f.t, f.rc = 11.0, (0.5, 9.4)
    assert f.run(f.handle(ev.ClockTick)) == []  # at the goal, the last item not reached yet
    f.last_reached = 1
    done = f.run(f.handle(ev.ClockTick))
    assert kinds(done) == ["PublishPlan", "PublishStatus"]
    assert (done[0].plan.status, done[0].plan.cells[-1]) == ("reached", (0, 9))
    assert done[1].detail == "reached goal [0, 9]"


def test_a_failed_upload_is_replanned_a_second_later(tmp_path):
    f = Fish(tmp_path)
    f.run(f.handle(ev.HeartbeatHeard))
    f.armed = False
    f.run(f.handle(ev.PositionValid))
    route, = f.handle(ev.ClockTick)
    (upload,) = f.run([f.outcome(route)][:0]) or f.core.handle(f.outcome(route))
    assert isinstance(upload, ev.Upload)
    f.t = 0.5
    assert f.core.handle(ev.Uploaded(f.view(), UploadResult(False, "timeout", 4.0, 5))) == []
    replan = f.core.mem.replan
    assert (replan.reason, replan.due, replan.urgent_at) == ("upload failed", pytest.approx(101.6), math.inf)
    assert f.core.state == FishState.WAITING_POSITION and f.core.plan is None


def test_an_obstacle_another_fish_reports_next_to_itself_is_merged(tmp_path):
    # fish 2 stopped a cell from the rock it found and reported it; the cells round fish 2 are
    # left out of this fish's own sonar (they echo fish 2), but not out of fish 2's report
    f = Fish(tmp_path)
    f.set_off()
    f.fleet.update_pose({"fish": 2, "row": 6, "col": 7, "lat": 0.0, "lon": 0.0})
    f.run(f.handle(ev.ObstaclesHeard, {"fish": 2, "cells": [[6, 6]], "cleared": []}))
    assert f.core.world.blocked[6, 6]


def test_a_lower_priority_fish_binds_only_when_it_planned_round_this_fishs_current_plan():
    fleet = FleetState({1: 1, 2: 1}, release_after_s=30.0)
    mine = Plan("t", 1, 7, 100.0, "planned", (0, 0), (0, 0), ((0, 0),), (100.0,))
    cells, times = tuple((5, c) for c in range(5)), (100.0, 101.0, 102.0, 103.0, 104.0)

    def other(status="planned", **extra):
        p = Plan("t", 2, 3, 100.0, status, cells[0], cells[-1], cells, times, **extra)
        fleet.update_plan(p)
        return p

    until = 102.5  # fish 1's commitment horizon: 2 cells at 1.25 s
    # fish 2 (lower priority) planned round plan 7 of fish 1 and still runs into it: it cannot give
    # way in time, so fish 1 keeps clear of its cells up to the horizon
    bound = fleet.binding(1, mine, other(planned_round={"1": 7}), until, now_mono=0.0)
    assert bound.cells == ((5, 0), (5, 1), (5, 2)) and bound.until == 103.0
    # it planned round an older plan of fish 1 (both replanned at once): it gives way on hearing plan 7
    assert fleet.binding(1, mine, other(planned_round={"1": 6}), until, now_mono=0.0) is None
    assert fleet.binding(1, mine, other(planned_round={}), until, now_mono=0.0) is None
    # a plan that does not say what it planned round (a resumed mission) binds
    assert fleet.binding(1, mine, other(), until, now_mono=0.0).cells == ((5, 0), (5, 1), (5, 2))
    # a fish that stopped binds with all its plan, whatever it planned round
    still = other(status="no_path", planned_round={})
    assert fleet.binding(1, mine, still, until, now_mono=0.0) is still


# ---- the replan scheduler ----------------------------------------------------


def test_triggers_in_the_debounce_window_join_the_first():
    s = ReplanScheduler(debounce_s=0.1, max_per_min=30)
    s.request("vertex conflict", now=100.0, urgent_at=500.0)
    s.request("running late", now=100.05)
    assert (s.due, s.reason, s.urgent_at) == (100.1, "vertex conflict", 500.0)


def test_a_more_urgent_trigger_brings_its_reason_and_urgency():
    s = ReplanScheduler(debounce_s=0.1, max_per_min=30)
    s.request("vertex conflict", now=100.0, urgent_at=500.0)
    s.request("obstacle at [3, 4] near the path", now=100.02, urgent_at=-math.inf)
    assert (s.due, s.reason, s.urgent_at) == (100.1, "obstacle at [3, 4] near the path", -math.inf)


def test_a_zero_delay_trigger_brings_the_replan_forward():
    s = ReplanScheduler(debounce_s=0.1, max_per_min=30)
    s.request("obstacle", now=100.0, urgent_at=-math.inf)
    s.request("obstacle close ahead", now=100.01, urgent_at=-math.inf, delay_s=0.0)
    assert s.due == 100.01
    assert s.take(100.0, fleet_now=0.0) is None
    assert s.take(100.01, fleet_now=0.0) == ("obstacle", True)  # as urgent, not more: the first reason stays
    assert s.due is None


def test_the_rate_limit_defers_what_is_not_urgent_and_lets_urgent_replans_through():
    s = ReplanScheduler(debounce_s=0.1, max_per_min=4)
    for k in range(4):
        assert s.admit("conflict", urgent=False, now=10.0 + k)
    assert not s.admit("vertex conflict", urgent=False, now=20.0)
    assert (s.due, s.reason) == (21.1, "vertex conflict")  # tried again a second (and the debounce) later
    s.due = None
    assert all(s.admit("obstacle", urgent=True, now=21.0 + k) for k in range(4 * (URGENT_REPLAN_FACTOR - 1)))
    assert not s.admit("obstacle", urgent=True, now=30.0)  # a loop: even urgent replans wait beyond twice the limit
    assert s.admit("obstacle", urgent=False, now=85.0)  # a minute after the last one, room again


def test_through_the_core_a_deferred_replan_plans_nothing(tmp_path):
    f = Fish(tmp_path)
    f.set_off()
    for k in range(3):  # the start and these three: the limit of the test config
        f.t = 1.0 + k
        f.rc = (0.5, 0.5 + f.t / 1.25)  # on schedule along row 0
        f.core.mem.replan.request("running late", f.view().mono_s, delay_s=0.0)
        assert kinds(f.run(f.handle(ev.ClockTick)))[:1] == ["PlanRoute"]  # planned, uploaded and started
    f.t = 5.0
    f.rc = (0.5, 0.5 + f.t / 1.25)
    f.core.mem.replan.request("running late", f.view().mono_s, delay_s=0.0)
    assert f.handle(ev.ClockTick) == []
    assert f.core.mem.replan.due == pytest.approx(100.0 + 5.0 + 1.1)


# ---- the vehicle's geofence -------------------------------------------------


def exclusion(f: Fish, corners) -> list:
    """Fence items of an exclusion polygon through grid points (row, col)."""
    spec = f.cfg.grid
    return fence_items([Area.polygon([spec.ne_to_latlon(-r, c) for r, c in corners], inclusion=False)])


FENCED = {(0, 4), (0, 5), (1, 4), (1, 5)}  # the cells of the square from grid point (0, 4) to (2, 6)


def test_a_fence_across_the_route_is_charted_shared_and_planned_round(tmp_path):
    f = Fish(tmp_path)
    f.set_off()
    f.fence = exclusion(f, [(0, 4), (0, 6), (2, 6), (2, 4)])
    f.t = 0.5
    done = f.run(f.handle(ev.FenceDownloaded, tuple(f.fence), None))
    assert kinds(done) == ["PublishObstacles"] and done[0].blocked == FENCED and done[0].cleared == frozenset()
    assert {(int(r), int(c)) for r, c in zip(*f.core.world.blocked.nonzero())} == FENCED
    assert f.core.mem.replan.due is not None
    f.t, f.rc = 0.7, (0.5, 0.5 + 0.7 * 0.8)  # on schedule
    done = f.run(f.handle(ev.ClockTick))
    assert kinds(done) == ["PlanRoute", "Upload", "PrepareStart", "PublishPlan", "StartMission", "PublishStatus"]
    plan = done[3].plan
    assert plan.cells[-1] == (0, 9)
    # the waypoint legs, sampled every 1/100 cell, keep out of the fenced square (rows 0..2, columns 4..6)
    legs = [((a.row + 0.5, a.col + 0.5), (b.row + 0.5, b.col + 0.5)) for a, b in zip(plan.waypoints, plan.waypoints[1:])]
    samples = [(r0 + (r1 - r0) * k / 100, c0 + (c1 - c0) * k / 100) for (r0, c0), (r1, c1) in legs for k in range(101)]
    assert not [p for p in samples if p[0] < 2 and 4 < p[1] < 6]
    # the same fence read again changes nothing; a fence removed frees the cells for the fleet
    assert f.run(f.handle(ev.FenceDownloaded, tuple(f.fence), None)) == []
    (freed,) = [a for a in f.run(f.handle(ev.FenceDownloaded, (), None)) if isinstance(a, ev.PublishObstacles)]
    assert freed.cleared == FENCED and not f.core.world.blocked.any()


def bad_fence(f: Fish, kind: str) -> list:
    """A fence that breaks one rule: a triangle or a circle off the route, spoilt."""
    tri = exclusion(f, [(5, 1), (5, 3), (7, 3)])
    circle = fence_items([Area.circle(f.cfg.grid.cell_latlon((6, 6)), 1.0, inclusion=False)])
    if kind == "two vertices":
        return tri[:2]
    if kind == "counts disagree":
        return [tri[0], dict_replace(tri[1], param1=4.0), tri[2]]
    if kind == "off the globe":
        return [dict_replace(i, x=910_000_000) for i in tri]
    return [dict_replace(circle[0], param1=-1.0)]


@pytest.mark.parametrize("kind, line", [
    ("two vertices", "fence item 0: polygon of 3 vertices has only 2 items left in the fence"),
    ("counts disagree", "fence item 0: vertex 1 of a 3-vertex polygon is item 1 with command 5002 and vertex count 4"),
    ("off the globe", "fence item 0: latitude 91.0 is not in [-90, 90]"),
    ("negative radius", "fence item 0: circle radius -1.0 m is not a positive number"),
])
def test_bad_fence_items_are_refused_with_a_log_line_and_leave_the_map(tmp_path, caplog, kind, line):
    f = Fish(tmp_path)
    f.set_off()
    f.run(f.handle(ev.FenceDownloaded, tuple(exclusion(f, [(0, 4), (0, 6), (2, 6), (2, 4)])), None))
    before = f.core.world.blocked.copy()
    items = tuple(bad_fence(f, kind))
    with caplog.at_level("ERROR", logger="shoal.companion"):
        assert f.run(f.handle(ev.FenceDownloaded, items, None)) == []
        assert f.run(f.handle(ev.FenceDownloaded, items, None)) == []  # read again: refused without a new line
    refused = [r.getMessage() for r in caplog.records if "fence refused" in r.getMessage()]
    assert len(refused) == 1 and refused[0].startswith("fish 1: vehicle's fence refused") and line in refused[0]
    assert (f.core.world.blocked == before).all()


def dict_replace(item, **changes):
    return type(item)(**{**vars(item), **changes})


def test_the_fence_is_read_again_when_the_vehicle_reports_another_mission(tmp_path, caplog):
    f = Fish(tmp_path)
    f.mission_total = 3
    f.set_off()
    assert "DownloadFence" not in kinds(f.run(f.handle(ev.ClockTick)))  # no poll period here (fence_poll_s 0)
    uploaded = len(f.core.voyage.pending.items)
    for own in (uploaded, uploaded - 1):  # the mission the companion uploaded, counted with home or without
        f.mission_total = own
        assert "DownloadFence" not in kinds(f.run(f.handle(ev.ClockTick)))
    f.mission_total = uploaded + 7  # another mission: ground stations upload mission and fence together
    assert "DownloadFence" in kinds(f.run(f.handle(ev.ClockTick)))
    with caplog.at_level("WARNING", logger="shoal.companion"):
        assert f.run(f.handle(ev.FenceDownloaded, (), "fish 1: fence download failed: timeout")) == []
    assert "cannot download the vehicle's fence (fish 1: fence download failed: timeout)" in caplog.text


def test_no_fence_download_starts_while_a_replan_is_under_way(tmp_path):
    f = Fish(tmp_path)
    f.mission_total = 3
    f.set_off()
    f.core.voyage.working = "uploading"  # the link takes one transfer at a time: the upload goes first
    f.mission_total = len(f.core.voyage.pending.items) + 7
    assert "DownloadFence" not in kinds(f.run(f.handle(ev.ClockTick)))
    f.core.voyage.working = None
    assert "DownloadFence" in kinds(f.run(f.handle(ev.ClockTick)))


def test_a_holding_fish_whose_goal_was_another_fishs_echo_replans_when_that_fish_is_seen_there(tmp_path):
    # this fish's goal was reported blocked: another fish sat there before its pose was heard, and
    # its echo was taken for a rock; the pose of a fish in that cell proves it is water
    f = Fish(tmp_path)
    f.set_off()
    for t in (0.5, 1.0):  # the first time the fish plans to it once all the same (`Hazards.doubt_goal`)
        f.run(f.handle(ev.ObstaclesHeard, {"fish": 2, "cells": [[0, 9]], "cleared": []}))
        assert f.core.world.blocked[0, 9]
        f.t = t
        done = f.run(f.handle(ev.ClockTick))
    assert f.core.state == FishState.HOLDING, kinds(done)  # the goal is a blocked cell: no path
    f.t = 5.0
    assert f.handle(ev.PoseHeard, {"fish": 2, "row": 0, "col": 9, "stamp": T0 + 5.0}, 105.0) == []
    assert not f.core.world.blocked[0, 9]
    assert f.core.mem.replan.reason == "map changed"
    f.t = 7.0
    done = f.run(f.handle(ev.ClockTick))
    published = [a.plan for a in done if isinstance(a, ev.PublishPlan)]
    assert f.core.state == FishState.RUNNING, kinds(done)
    assert [(p.status, p.cells[-1]) for p in published] == [("planned", (0, 9))]


def test_after_the_upload_a_conflict_where_the_fish_stands_does_not_keep_it_from_starting(tmp_path):
    f = fish_2_after_fish_1(tmp_path)
    _, upload = replan_to_upload(f)
    # a new plan of fish 1 passes the cell fish 2 stands in, now: not starting would not avoid it
    f.fleet.update_plan(Plan("t", 1, 9, T0, "planned", (1, 0), (3, 0), ((1, 0), (2, 0), (3, 0)),
                             (T0, T0 + 0.2, T0 + 1.45)))
    f.t = 0.4
    assert kinds(f.core.handle(f.outcome(upload))) == ["PrepareStart"]


def test_a_tick_takes_the_latest_pose_and_plan_of_each_fish_and_every_report_in_order():
    from companion.agent.executor import _latest

    def plan(fish, seq):
        return Plan("t", fish, seq, T0, "planned", (0, 0), (0, 1), ((0, 0), (0, 1)), (T0, T0 + 1.25))

    def pose(fish, stamp):
        return ({"fish": fish, "stamp": stamp}, 100.0 + stamp)

    queued = [("pose", pose(1, 0.0)), ("plan", plan(1, 7)), ("obstacles", {"fish": 1, "cells": [[3, 3]]}),
              ("pose", pose(2, 0.0)), ("pose", pose(1, 0.5)), ("plan", plan(1, 9)), ("plan", plan(2, 4)),
              ("plan", plan(1, 8)), ("obstacles", {"fish": 2, "cells": [[5, 5]]})]
    poses, plans, reports = _latest(queued)
    assert poses == [pose(1, 0.5), pose(2, 0.0)]
    assert [(p.fish, p.seq) for p in plans] == [(1, 9), (2, 4)]  # a late plan 8 does not replace 9
    assert reports == [{"fish": 1, "cells": [[3, 3]]}, {"fish": 2, "cells": [[5, 5]]}]


def test_a_goal_blocked_by_echoes_only_is_planned_to_once_and_held_off_when_they_come_back(tmp_path):
    f = Fish(tmp_path)
    f.set_off()
    report = {"fish": 2, "cells": [[0, 9]], "cleared": []}  # another fish's sonar: an "obstacle" on fish 1's goal
    f.run(f.handle(ev.ObstaclesHeard, report))
    assert f.core.world.blocked[0, 9]
    f.t = 0.5
    done = f.run(f.handle(ev.ClockTick))
    assert not f.core.world.blocked[0, 9] and f.core.mem.state == FishState.RUNNING
    assert kinds(done)[:1] == ["PlanRoute"] and f.core.plan.cells[-1] == (0, 9)
    f.run(f.handle(ev.ObstaclesHeard, report))  # found again: a rock really there
    f.t = 1.0
    f.run(f.handle(ev.ClockTick))
    assert f.core.world.blocked[0, 9] and f.core.mem.state == FishState.HOLDING and f.core.plan.status == "no_path"
