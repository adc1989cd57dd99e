"""Reservations, conflicts and the fleet priority rule (companion.fleet), on plans checkable by hand."""

import dataclasses
import json
import math

from hypothesis import given, settings
from hypothesis import strategies as st

from companion.bus import Plan
from companion.conflict import first_conflict, first_swap, occupancy
from companion.fleet import TRAIL_S, FleetState, committed, outranks
from companion.track import stops, timed_track


def plan(fish, cells, times, status="planned", seq=1):
    cells = tuple(tuple(c) for c in cells)
    return Plan("f", fish, seq, times[0], status, cells[0], cells[-1], cells, tuple(times))


def test_occupancy_widens_every_cell_and_holds_the_last_one_forever():
    p = plan(1, [(0, 0), (0, 1), (0, 2)], [10.0, 11.0, 12.0])
    assert occupancy(p, 0.5).intervals() == [((0, 0), 9.5, 11.5), ((0, 1), 10.5, 12.5), ((0, 2), 11.5, math.inf)]


def test_vertex_conflict_same_cell_overlapping_times():
    a = plan(1, [(0, 0), (0, 1), (0, 2)], [0.0, 1.0, 2.0])
    b = plan(2, [(1, 1), (0, 1), (-1, 1)], [0.5, 1.5, 2.5])
    c = first_conflict(a, b, 0.0)
    assert (c.kind, c.cell, c.t, c.other) == ("vertex", (0, 1), 1.5, 2)


def test_no_conflict_when_times_are_apart_and_margin_makes_one():
    a = plan(1, [(0, 0), (0, 1), (0, 2)], [0.0, 1.0, 2.0])
    b = plan(2, [(1, 1), (0, 1), (-1, 1)], [3.0, 4.0, 5.0])  # b in (0,1) over [4, 5], a over [1, 2]
    assert first_conflict(a, b, 0.0) is None
    c = first_conflict(a, b, 2.0)  # b's interval widened to [2, 7] touches a's [1, 2]
    assert (c.kind, c.cell, c.t) == ("vertex", (0, 1), 2.0)


def test_swap_conflict_adjacent_cells_exchanged_in_the_same_interval():
    # a: (0,0) -> (0,1) over [0, 1]; b: (0,1) -> (0,0) over [0, 1]; then both leave to far cells at 1
    a = plan(1, [(0, 0), (0, 1), (3, 3)], [0.0, 1.0, 1.0])
    b = plan(2, [(0, 1), (0, 0), (4, 4)], [0.0, 1.0, 1.0])
    c = first_conflict(a, b, 0.0)
    assert (c.kind, c.cell, c.t, c.other) == ("swap", (0, 0), 0.0, 2)


def test_swap_in_disjoint_intervals_is_no_conflict():
    a = plan(1, [(0, 0), (0, 1), (3, 3)], [0.0, 1.0, 1.0])
    b = plan(2, [(5, 5), (0, 1), (0, 0), (4, 4)], [0.0, 5.0, 6.0, 6.0])
    assert first_conflict(a, b, 0.0) is None


def test_goal_is_held_forever():
    parked = plan(1, [(2, 2)], [0.0], status="reached")
    late = plan(2, [(2, 1), (2, 2), (2, 3)], [1000.0, 1001.0, 1002.0])
    c = first_conflict(late, parked, 0.0)
    assert (c.kind, c.cell, c.t, c.other) == ("vertex", (2, 2), 1001.0, 1)


def test_disjoint_paths_do_not_conflict():
    a = plan(1, [(0, 0), (0, 1)], [0.0, 1.0])
    b = plan(2, [(5, 0), (5, 1)], [0.0, 1.0])
    assert first_conflict(a, b, 3.0) is None


def test_outranks_lower_number_first_then_lower_id():
    assert outranks(1, 5, 2, 1)
    assert not outranks(2, 1, 1, 5)
    assert outranks(3, 2, 3, 4)
    assert not outranks(3, 4, 3, 2)


def test_stale_seq_is_rejected_and_counted_duplicate_is_not_counted():
    fs = FleetState({}, release_after_s=30.0)
    assert fs.update_plan(plan(1, [(0, 0)], [0.0], seq=5))
    assert not fs.update_plan(plan(1, [(0, 1)], [0.0], seq=4))
    assert fs.stale == 1
    assert not fs.update_plan(plan(1, [(0, 1)], [0.0], seq=5))  # the same plan heard twice
    assert fs.stale == 1
    assert fs.update_plan(plan(1, [(0, 2)], [0.0], seq=6))
    assert fs.peers[1].plan.cells == ((0, 2),)


def test_plans_to_respect_higher_priority_and_every_still_fish():
    fs = FleetState({1: 2, 2: 1, 3: 3}, release_after_s=30.0)  # fish 2 first, then 1, then 3
    p1 = plan(1, [(0, 0), (0, 1)], [0.0, 1.0])
    p2 = plan(2, [(1, 0), (1, 1)], [0.0, 1.0])
    p3 = plan(3, [(2, 2)], [0.0], status="holding")
    for p in (p1, p2, p3):
        fs.update_plan(p)
    assert fs.plans_to_respect(2, now_mono=0.0) == [p3]
    assert fs.plans_to_respect(1, now_mono=0.0) == [p2, p3]
    assert fs.plans_to_respect(3, now_mono=0.0) == [p1, p2]


def test_a_lower_priority_fish_is_respected_for_its_committed_cells_only():
    fs = FleetState({}, release_after_s=30.0)
    p2 = plan(2, [(0, 0), (0, 1), (0, 2), (0, 3)], [10.0, 11.0, 12.0, 13.0])
    fs.update_plan(p2)
    assert fs.plans_to_respect(1, now_mono=0.0) == []  # no commitment asked: the old rule
    (bound,) = fs.plans_to_respect(1, now_mono=0.0, commit_until=11.5)
    assert bound.cells == ((0, 0), (0, 1))
    # cell [0, 1] is held until fish 2 leaves it at 12 s (widened by the margin), not for good
    assert occupancy(bound, 0.5).intervals() == [((0, 0), 9.5, 11.5), ((0, 1), 10.5, 12.5)]
    assert fs.plans_to_respect(3, now_mono=0.0, commit_until=11.5) == [p2]  # fish 2 outranks 3: all of it


def test_a_lower_priority_fish_that_reacts_slowly_is_respected_for_as_much_longer():
    fs = FleetState({}, release_after_s=30.0)
    p2 = dataclasses.replace(plan(2, [(0, 0), (0, 1), (0, 2), (0, 3)], [10.0, 11.0, 12.0, 13.0]), react_s=1.0)
    fs.update_plan(p2)
    # the cells fish 2 enters by 11.5 s plus the second it takes to change course
    (bound,) = fs.plans_to_respect(1, now_mono=0.0, commit_until=11.5)
    assert (bound.cells, bound.until) == (((0, 0), (0, 1), (0, 2)), 13.0)


def test_committed_part_of_a_plan_starting_later_is_its_first_cell():
    p = plan(2, [(0, 0), (0, 1)], [10.0, 11.0])
    assert committed(p, 5.0).cells == ((0, 0),)
    assert committed(p, 5.0).until == 11.0


def test_priority_defaults_to_id():
    fs = FleetState({}, release_after_s=30.0)
    fs.update_plan(plan(1, [(0, 0), (0, 1)], [0.0, 1.0]))
    fs.update_plan(plan(2, [(1, 0), (1, 1)], [0.0, 1.0]))
    assert [p.fish for p in fs.plans_to_respect(2, now_mono=0.0)] == [1]
    assert fs.plans_to_respect(1, now_mono=0.0) == []


def test_lost_fish_is_released_after_release_after_s():
    fs = FleetState({}, release_after_s=30.0)
    p1 = plan(1, [(0, 0), (0, 1)], [0.0, 1.0])
    fs.update_plan(p1)
    fs.set_alive(1, False, now=100.0)
    assert fs.plans_to_respect(2, now_mono=130.0) == [p1]  # exactly release_after_s: still held
    assert fs.plans_to_respect(2, now_mono=130.5) == []
    fs.set_alive(1, True)
    assert fs.plans_to_respect(2, now_mono=1000.0) == [p1]


def test_the_cells_round_other_fish_leave_out_the_asking_fish_and_follow_the_fish_for_a_while():
    fs = FleetState({}, release_after_s=30.0)
    fs.update_pose({"fish": 1, "row": 3, "col": 4, "lat": 0.0, "lon": 0.0}, now=100.0)
    fs.update_pose({"fish": 2, "row": 5, "col": 6, "lat": 0.0, "lon": 0.0}, now=100.0)
    cells = {(r, c) for r in range(-5, 15) for c in range(-5, 15)}

    def square(r, c):
        return {(r + dr, c + dc) for dr in range(-2, 3) for dc in range(-2, 3)}

    def around(fish, late):
        return {c for c in cells if c in fs.around_others(fish, late)}

    assert around(1, False) == around(1, True) == square(5, 6)
    assert around(3, False) == square(5, 6) | square(3, 4)
    # it moved on: a ping read late may have seen it where it was; one read at once, only where it is
    fs.update_pose({"fish": 2, "row": 10, "col": 10, "lat": 0.0, "lon": 0.0}, now=101.0)
    fs.update_pose({"fish": 1, "row": 3, "col": 4, "lat": 0.0, "lon": 0.0}, now=101.0)
    assert around(1, True) == square(5, 6) | square(10, 10) and around(1, False) == square(10, 10)
    # ... until it left them TRAIL_S ago; fish 1's own trail is never left out, though fish 2 was there
    fs.update_pose({"fish": 2, "row": 10, "col": 10, "lat": 0.0, "lon": 0.0}, now=101.0 + TRAIL_S + 0.1)
    assert around(1, True) == square(10, 10)
    fs.update_pose({"fish": 1, "row": 9, "col": 9, "lat": 0.0, "lon": 0.0}, now=101.0 + TRAIL_S + 0.1)
    assert around(2, True) == square(3, 4) | square(9, 9) and around(2, False) == square(9, 9)
    assert around(1, False) == square(10, 10)


def test_a_companion_serving_some_fish_ranks_the_others_by_the_fleet_config(tmp_path):
    from companion.config import load_fleet
    from companion.daemon import Companion

    (tmp_path / "fleet.toml").write_text(
        '[grid]\nrows = 3\ncols = 3\ncell_m = 1.0\norigin = [33.8, -118.4]\ndepth_m = 2.0\n'
        '[[fish]]\nid = 1\nconnection = "tcp:127.0.0.1:1"\ngoal = [2, 2]\npriority = 5\n'
        '[[fish]]\nid = 2\nconnection = "tcp:127.0.0.1:2"\ngoal = [0, 0]\npriority = 1\n')
    full = load_fleet(tmp_path / "fleet.toml")
    comp = Companion(full.select([1]), use_bus=False, priorities={f.id: f.priority for f in full.fish})
    assert (comp.fleet_state.priority(1), comp.fleet_state.priority(2)) == (5, 1)
    alone = Companion(full.select([1]), use_bus=False)
    assert alone.fleet_state.priority(2) == 2  # unknown fish: priority = id


def test_a_companion_reads_every_eight_fish_links_on_a_thread_of_their_own(tmp_path):
    from companion.config import load_fleet
    from companion.daemon import Companion

    (tmp_path / "fleet.toml").write_text(
        '[grid]\nrows = 9\ncols = 9\ncell_m = 1.0\norigin = [33.8, -118.4]\ndepth_m = 2.0\n' + "".join(
            f'[[fish]]\nid = {i}\nconnection = "tcp:127.0.0.1:{i}"\ngoal = [8, {i - 1}]\n' for i in range(1, 10)))
    comp = Companion(load_fleet(tmp_path / "fleet.toml"), use_bus=False)
    try:
        assert [[a.fish.id for a in comp.agents if a.readers is r] for r in comp.readers] == [
            [1, 2, 3, 4, 5, 6, 7, 8], [9]]
    finally:
        comp.close()


def test_what_a_fish_publishes_reaches_its_siblings_in_the_process_and_not_itself(tmp_path):
    from companion.agent import events as ev
    from companion.config import load_fleet
    from companion.daemon import Companion

    (tmp_path / "fleet.toml").write_text(
        '[grid]\nrows = 3\ncols = 3\ncell_m = 1.0\norigin = [33.8, -118.4]\ndepth_m = 2.0\n' + "".join(
            f'[[fish]]\nid = {i}\nconnection = "tcp:127.0.0.1:{i}"\ngoal = [2, 2]\n' for i in (1, 2, 3)))
    comp = Companion(load_fleet(tmp_path / "fleet.toml"), use_bus=False)
    one, two, three = comp.agents
    p = plan(1, [(0, 0), (0, 1)], [100.0, 101.25])
    one.carry_out([ev.PublishPlan(p)])
    one.carry_out([ev.PublishPlan(p, repeat=1)])  # a repeat is nobody's news
    assert comp.fleet_state.latest_plan(1) is p
    assert list(one.events) == [] and list(two.events) == list(three.events) == [("plan", p)]


def test_bench_fleet_explains_a_collision_with_the_plans_followed():
    from companion.bench.fleet import computed, explain_collisions

    def plan(fish, seq, stamp, cells, times, status="planned"):
        return {"fish": fish, "seq": seq, "stamp": stamp, "cells": cells, "times": times, "status": status,
                "planner": {"elapsed_s": 0.1}}

    plans = [plan(1, 1, 1000.0, [[0, 0], [0, 1], [0, 2]], [1000.0, 1001.0, 1002.0]),
             plan(2, 1, 1000.0, [[1, 2], [0, 2]], [1000.0, 1003.0]),
             plan(2, 2, 1003.5, [[0, 2]], [1003.5], status="reached")]  # stamped after the collision
    events = [{"t": 2.5, "event": "collision", "fish": 1, "cell": [0, 2], "kind": "fish", "other": 2},
              {"t": 2.6, "event": "mission_complete", "fish": 1}]
    assert explain_collisions(events, plans, unix_start_s=1000.0) == [
        "  t=2.5 s: fish 1 hit fish 2 at [0, 2]",
        "    fish 1: plan 1 (planned, 2.5 s old) has it in [0, 2]",
        "    fish 2: plan 1 (planned, 2.5 s old) has it in [1, 2]",
    ]
    # computed plans: fish 2's 'reached' is not a plan it computed
    assert [(p["fish"], p["seq"]) for p in computed(plans)] == [(1, 1), (2, 1)]


def test_bench_fleet_closest_approach_is_over_fish_at_the_same_tick(tmp_path):
    from companion.bench.fleet import closest_approach

    rows = [{"t": 0.0, "fish": 1, "north": 0.0, "east": 0.0}, {"t": 0.0, "fish": 2, "north": 0.0, "east": 3.0},
            {"t": 0.0, "fish": 3, "north": 4.0, "east": 0.0},
            {"t": 0.1, "event": "mission_complete", "fish": 3},
            {"t": 0.1, "fish": 1, "north": 0.0, "east": 1.0}, {"t": 0.1, "fish": 2, "north": 0.0, "east": 2.2},
            # fish 3 at fish 1's old place a tick later is no approach
            {"t": 0.2, "fish": 3, "north": 0.0, "east": 1.0}, {"t": 0.2, "fish": 2, "north": 0.0, "east": 5.0}]
    log = tmp_path / "log.jsonl"
    log.write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert closest_approach(log) == {"distance_m": 1.2, "t": 0.1, "fish": [1, 2]}


def test_bench_fleet_deals_fish_to_processes_and_rewrites_their_endpoints():
    from companion.bench.fleet import rewrite_config, split

    assert split(list(range(1, 8)), 3) == [[1, 4, 7], [2, 5], [3, 6]]
    assert split([1, 2], 4) == [[1], [2]]
    text = ('listen = ["tcp/127.0.0.1:7447"]\nconnect = []\n[[fish]]\nid = 1\nconnection = "tcp:127.0.0.1:5760"\n'
            '[[fish]]\nid = 3\nconnection = "tcp:127.0.0.1:5780"\n')

    class Cfg:
        fish = [type("F", (), {"id": 1}), type("F", (), {"id": 3})]
        chart = None

    assert rewrite_config(text, Cfg, 9000, "tcp/127.0.0.1:1", ["tcp/127.0.0.1:2", "tcp/127.0.0.1:3"]) == (
        'listen = ["tcp/127.0.0.1:1"]\nconnect = ["tcp/127.0.0.1:2", "tcp/127.0.0.1:3"]\n[[fish]]\nid = 1\n'
        'connection = "tcp:127.0.0.1:9000"\n[[fish]]\nid = 3\nconnection = "tcp:127.0.0.1:9020"\n')
    # through a router: client mode, no listener, the router as the one endpoint
    assert rewrite_config('mode = "peer"\n' + text, Cfg, 9000, None, ["tcp/127.0.0.1:5"], mode="client") == (
        'mode = "client"\nlisten = []\nconnect = ["tcp/127.0.0.1:5"]\n[[fish]]\nid = 1\n'
        'connection = "tcp:127.0.0.1:9000"\n[[fish]]\nid = 3\nconnection = "tcp:127.0.0.1:9020"\n')


def test_a_fish_waits_for_the_first_plans_of_the_fish_that_outrank_it():
    state = FleetState({1: 1, 2: 1, 3: 0, 4: 1}, release_after_s=30.0)  # fish 3 has priority 0: first
    assert state.waiting_for(3) == []
    assert state.waiting_for(1) == [3]
    assert state.waiting_for(4) == [3, 1, 2]
    state.update_plan(plan(3, [[0, 0]], [0.0]))
    state.update_plan(plan(2, [[0, 1]], [0.0]))
    assert state.waiting_for(4) == [1]
    assert state.waiting_for(1) == []


def test_after_the_wait_a_fish_waits_only_for_the_fish_that_are_up():
    state = FleetState({1: 1, 2: 2, 3: 3}, release_after_s=30.0)
    state.update_pose({"fish": 2, "row": 0, "col": 0, "lat": 0.0, "lon": 0.0})  # fish 2 is up; fish 1 never came
    assert state.waiting_for(3) == [1, 2]
    assert state.waiting_for(3, live_only=True) == [2]
    state.set_alive(2, False)
    assert state.waiting_for(3, live_only=True) == []


def test_a_track_is_published_from_where_the_fish_sets_off():
    first = last = {(0, 0): 10.0, (0, 4): 15.0}
    # from the start cell's centre due east along row 0: five cells, one every 1.25 s
    assert timed_track(stops([(0, 0), (0, 4)], first, last)) == (
        [(0, 0), (0, 1), (0, 2), (0, 3), (0, 4)], [10.0, 11.25, 12.5, 13.75, 15.0])
    # the fish is near the bottom of its cell (row 0.9): the line it swims to (0.5, 4.5) is within
    # 0.35 cells of row 1 up to column 3, so those cells of row 1 are published too
    cells, _ = timed_track(stops([(0, 0), (0, 4)], first, last, origin=(0.9, 0.5)))
    assert set(cells) == {(0, 0), (0, 1), (0, 2), (0, 3), (0, 4), (1, 0), (1, 1), (1, 2), (1, 3)}
    # back through the start cell's centre first: row 0 only
    cells, _ = timed_track(stops([(0, 0), (0, 4)], first, last, origin=(0.9, 0.5), via_start=True))
    assert cells == [(0, 0), (0, 1), (0, 2), (0, 3), (0, 4)]


def test_a_fish_that_is_not_moving_holds_all_its_cells_for_good():
    p = plan(3, [(4, 4), (4, 5), (5, 5)], [20.0, 20.0, 20.0], status="no_path")
    assert occupancy(p, 1.0).intervals() == [((4, 4), 19.0, math.inf), ((4, 5), 19.0, math.inf), ((5, 5), 19.0, math.inf)]
    # a fish passing the corner cell [4, 5] long after it stopped runs into it
    passing = plan(1, [(3, 5), (4, 5), (4, 6)], [100.0, 101.0, 102.0])
    c = first_conflict(passing, p, 1.0)
    assert (c.kind, c.cell, c.other) == ("vertex", (4, 5), 3)
    # and it swaps with nobody: [4, 4] -> [4, 5] is not a step of a fish that stands still
    assert first_swap(plan(1, [(4, 5), (4, 4)], [20.0, 20.0]), p) is None
    assert first_swap(plan(1, [(4, 5), (4, 4)], [20.0, 20.0]), dataclasses.replace(p, status="planned")).cell == (4, 5)


def conflict_by_hand(mine: Plan, other: Plan, margin_s: float, swaps_only: bool = False):
    """The earliest conflict, read interval by interval and step by step (of equal times, the first
    vertex conflict along ``mine``, then the first swap)."""
    occ = occupancy(other, margin_s).intervals()
    found = []
    for cell, lo, hi in () if swaps_only else occupancy(mine, 0.0).intervals():
        t = min((max(lo, olo) for c, olo, ohi in occ if c == cell and lo <= ohi and olo <= hi), default=None)
        if t is not None:
            found.append(("vertex", cell, t))
    if mine.moving and other.moving:
        for i in range(len(mine.cells) - 1):
            c1, c2 = mine.cells[i], mine.cells[i + 1]
            for k in range(len(other.cells) - 1):
                if c1 != c2 and other.cells[k] == c2 and other.cells[k + 1] == c1 and \
                        mine.times[i] <= other.times[k + 1] and other.times[k] <= mine.times[i + 1]:
                    found.append(("swap", c1, max(mine.times[i], other.times[k])))
    return min(found, key=lambda f: f[2]) if found else None


@st.composite
def small_plans(draw, fish):
    n = draw(st.integers(1, 8))
    cells = [(draw(st.integers(0, 3)), draw(st.integers(0, 3)))]
    for _ in range(n - 1):  # steps to a neighbour, or waits
        r, c = cells[-1]
        cells.append((r + draw(st.integers(-1, 1)), c + draw(st.integers(-1, 1))))
    t, times = draw(st.floats(0.0, 5.0)), []
    for _ in cells:
        times.append(t)
        t += draw(st.sampled_from([0.5, 1.0, 1.4]))
    status = draw(st.sampled_from(["planned", "planned", "holding"]))
    return Plan("f", fish, 1, 0.0, status, cells[0], cells[-1], tuple(cells), tuple(times),
                until=draw(st.one_of(st.none(), st.just(t))))


@settings(max_examples=300, deadline=None)
@given(small_plans(1), small_plans(2), st.sampled_from([0.0, 0.5, 1.8]))
def test_first_conflict_is_the_earliest_of_every_pair_of_intervals_and_steps(mine, other, margin_s):
    c = first_conflict(mine, other, margin_s)
    assert (None if c is None else (c.kind, c.cell, c.t)) == conflict_by_hand(mine, other, margin_s)
    # a swap mostly comes with a vertex conflict as early: the steps on their own
    swap = first_swap(mine, other)
    assert (None if swap is None else (swap.kind, swap.cell, swap.t)) == conflict_by_hand(mine, other, 0.0, True)


def test_a_pose_of_a_fish_whose_link_locates_it_is_not_put_in_the_pose_table_again():
    fs = FleetState({1: 1, 2: 2}, 30.0)
    fs.update_pose({"fish": 1, "row": 3, "col": 4, "lat": 33.8, "lon": -118.4, "vn": 0.5, "ve": 0.0,
                    "stamp": 10.0}, now=100.0, located=False)
    fs.update_pose({"fish": 2, "row": 5, "col": 6, "lat": 33.7, "lon": -118.3, "stamp": 11.0}, now=100.0)
    ids, rows = fs.poses.table()
    assert ids.tolist() == [2] and rows[0].tolist() == [33.7, -118.3, 0.0, 0.0, 11.0]
    assert fs.latest_pose(1)["row"] == 3  # still the fleet's latest pose of it, and its trail
