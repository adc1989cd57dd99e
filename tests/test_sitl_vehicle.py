"""The vehicle and the world without sockets: modes, mission runs, rates, collisions, sonar view."""

from __future__ import annotations

import math
import textwrap
from pathlib import Path

import numpy as np
import pytest

from companion.mavlink import MODE_AUTO, MODE_MANUAL, MODE_POSHOLD, mavlink
from sitl import telemetry
from sitl.commands import handle_message
from sitl.missions import Reply
from sitl.scenario import load_scenario
from sitl.streams import StreamRates
from sitl.vehicle import MissionRun
from sitl.world import World

M = mavlink
LINK = 1
HEAD = """
[grid]
rows = 10
cols = 10
cell_m = 1.0
origin = [33.8103, -118.3939]
[sim]
ekf_origin_delay_s = 1.0
physics_hz = 20.0
"""


def make_world(tmp_path: Path, body: str) -> World:
    path = tmp_path / "s.toml"
    path.write_text(HEAD + textwrap.dedent(body), encoding="utf-8")
    return World(load_scenario(path), unix_start_s=1_700_000_000.0)


def stamp(msg):
    msg.pack(M.MAVLink(None, srcSystem=255, srcComponent=190))
    return msg


def command(v, cmd: int, *params: float) -> int:
    """Send a COMMAND_LONG; return the result of its COMMAND_ACK."""
    p = list(params) + [0.0] * (7 - len(params))
    v.outbox.clear()
    handle_message(v, LINK, stamp(M.MAVLink_command_long_message(v.id, 1, cmd, 0, *p)), 0.0)
    acks = [r.msg for r in v.outbox if r.msg.get_type() == "COMMAND_ACK"]
    assert len(acks) == 1 and acks[0].command == cmd and acks[0].target_system == 255
    return acks[0].result


def upload(v, cells, depth_m: float = 2.0) -> None:
    """Upload waypoints at cell centres through the mission protocol."""
    items = [(0.0, 0.0)] + [v.grid.cell_latlon(c) for c in cells]
    handle_message(v, LINK, stamp(M.MAVLink_mission_count_message(v.id, 1, len(items), 0)), 0.0)
    for seq, (lat, lon) in enumerate(items):
        msg = M.MAVLink_mission_item_int_message(v.id, 1, seq, 6, 16, 0, 1, 0, 0, 0, 0,
                                                 round(lat * 1e7), round(lon * 1e7), -depth_m, 0)
        handle_message(v, LINK, stamp(msg), 0.0)
    acks = [r.msg.type for r in v.outbox if r.msg.get_type() == "MISSION_ACK"]
    assert acks == [M.MAV_MISSION_ACCEPTED]


def run(world: World, seconds: float) -> list[Reply]:
    out = []
    for _ in range(round(seconds * 20)):  # physics_hz = 20
        world.step(0.05)
        for v in world.vehicles.values():
            out.extend(v.drain())
    return out


ONE_FISH = """
[[fish]]
id = 1
start = [1, 1]
heading_deg = 90.0
"""


def test_auto_is_refused_until_the_ekf_origin_and_a_mission_exist(tmp_path):
    world = make_world(tmp_path, ONE_FISH)
    v = world.vehicles[1]
    assert command(v, M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MODE_AUTO) == M.MAV_RESULT_FAILED
    upload(v, [(1, 5)])
    assert command(v, M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MODE_AUTO) == M.MAV_RESULT_FAILED
    assert telemetry.local_position(v) is None and telemetry.global_position(v).lat == 0
    run(world, 1.0)
    assert v.ekf_ready and telemetry.local_position(v) is not None
    assert command(v, M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MODE_AUTO) == M.MAV_RESULT_ACCEPTED
    assert v.mode == MODE_AUTO and v.run is MissionRun.ACTIVE
    assert command(v, M.MAV_CMD_DO_SET_MODE, 0, MODE_POSHOLD) == M.MAV_RESULT_UNSUPPORTED  # no custom-mode flag
    assert command(v, M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 77) == M.MAV_RESULT_FAILED


def test_set_mode_message_is_acknowledged_with_command_11_like_ardupilot(tmp_path):
    v = make_world(tmp_path, ONE_FISH).vehicles[1]
    handle_message(v, LINK, stamp(M.MAVLink_set_mode_message(1, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MODE_POSHOLD)), 0.0)
    ack = v.outbox[-1]
    assert (ack.link, ack.msg.command, ack.msg.result, v.mode) == (LINK, 11, M.MAV_RESULT_ACCEPTED, MODE_POSHOLD)
    assert [(e["event"], e["mode"]) for e in v.events] == [("mode", "POSHOLD")]  # the world's at its next step


def test_an_armed_fish_in_auto_swims_each_segment_straight_and_reports_each_item(tmp_path):
    world = make_world(tmp_path, ONE_FISH)
    v = world.vehicles[1]
    run(world, 1.0)
    upload(v, [(1, 6), (6, 6)])
    command(v, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert command(v, M.MAV_CMD_MISSION_START) == M.MAV_RESULT_ACCEPTED
    worst_offset, out = 0.0, []
    for _ in range(400):  # 20 s
        out += run(world, 0.05)
        r, c = v.grid.ne_to_rc(v.pose.north_m, v.pose.east_m)
        offset = abs(r - 1.5) if c < 6.2 else abs(c - 6.5)  # distance from the two segments, in cells
        worst_offset = max(worst_offset, min(offset, math.hypot(r - 1.5, c - 6.5)))
    reached = [m.msg.seq for m in out if m.msg.get_type() == "MISSION_ITEM_REACHED"]
    assert reached == [1, 2] and v.run is MissionRun.COMPLETE and v.items_reached == 2
    assert worst_offset < 0.3  # within the acceptance radius of the straight lines
    assert v.cell == (6, 6) and v.pose.speed_mps == 0.0
    assert [e["event"] for e in world.events if e["event"] != "item_reached"] == ["mode", "mission_complete"]
    assert 9.3 <= v.distance_m <= 9.8  # 5 m + 5 m, less up to 0.25 m (the acceptance radius) at each waypoint


def test_disarming_in_auto_ends_the_run_and_the_fish_stops(tmp_path):
    world = make_world(tmp_path, ONE_FISH)
    v = world.vehicles[1]
    run(world, 1.0)
    upload(v, [(1, 8)])
    command(v, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    command(v, M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MODE_AUTO)
    run(world, 2.0)
    command(v, M.MAV_CMD_COMPONENT_ARM_DISARM, 0)
    where = (v.pose.north_m, v.pose.east_m)
    run(world, 2.0)
    assert (v.pose.north_m, v.pose.east_m) == where and v.run is MissionRun.IDLE
    assert [(e["event"], e.get("mode"), e.get("seq")) for e in world.events] == [
        ("mode", "AUTO", 1), ("mission_ended", None, 1)]


def test_a_new_mission_while_swimming_restarts_the_run_at_item_1(tmp_path):
    world = make_world(tmp_path, ONE_FISH)
    v = world.vehicles[1]
    run(world, 1.0)
    upload(v, [(1, 8)])
    command(v, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    command(v, M.MAV_CMD_MISSION_START)
    run(world, 2.0)
    upload(v, [(4, 4), (5, 4)])
    assert (v.mission.current_seq, v.run, len(v.mission.items)) == (1, MissionRun.ACTIVE, 3)
    out = run(world, 15.0)
    assert [m.msg.seq for m in out if m.msg.get_type() == "MISSION_ITEM_REACHED"] == [1, 2]


def test_rates_are_counted_in_sim_time_and_request_data_stream_sets_a_group(tmp_path):
    world = make_world(tmp_path, ONE_FISH)
    v = world.vehicles[1]
    out = run(world, 9.95)  # steps at 0.05 ... 9.95 s; what is due at 0 goes out at the first step

    def count(kind: str) -> int:
        return sum(1 for r in out if r.msg.get_type() == kind)

    assert (count("HEARTBEAT"), count("GLOBAL_POSITION_INT"), count("OBSTACLE_DISTANCE")) == (10, 40, 50)
    assert count("LOCAL_POSITION_NED") == 36  # none before the EKF origin at 1 s
    msg = stamp(M.MAVLink_request_data_stream_message(1, 1, M.MAV_DATA_STREAM_POSITION, 10, 1))
    handle_message(v, LINK, msg, 0.0)
    out = run(world, 10.0)  # steps at 10.0 ... 19.95 s: one at once, then at 10.05, 10.15, ... 19.95
    assert (count("GLOBAL_POSITION_INT"), count("LOCAL_POSITION_NED"), count("ATTITUDE")) == (101, 101, 40)


def test_stream_rates_honour_set_message_interval_semantics():
    s = StreamRates({33: 4.0})
    assert s.interval_us(33) == 250_000 and s.interval_us(99) == 0
    assert s.set_interval(33, 100_000) and s.interval_us(33) == 100_000
    assert s.set_interval(33, -1) and s.interval_us(33) == -1
    assert s.set_interval(33, 0) and s.interval_us(33) == 250_000
    assert not s.set_interval(99, 1000)


def test_request_message_sends_home_and_version_to_the_asking_link(tmp_path):
    world = make_world(tmp_path, ONE_FISH)
    v = world.vehicles[1]
    assert command(v, M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_HOME_POSITION) == M.MAV_RESULT_FAILED
    run(world, 1.0)
    assert command(v, M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_HOME_POSITION) == M.MAV_RESULT_ACCEPTED
    assert (v.outbox[-1].link, v.outbox[-1].msg.get_type()) == (LINK, "HOME_POSITION")
    assert command(v, M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == M.MAV_RESULT_ACCEPTED
    assert v.outbox[-1].msg.get_type() == "AUTOPILOT_VERSION"
    assert command(v, 31999) == M.MAV_RESULT_UNSUPPORTED


def test_a_collision_is_counted_once_when_it_starts(tmp_path):
    world = make_world(tmp_path, """
        [[uncharted]]
        cells = [[1, 3], [1, 4]]
    """ + ONE_FISH)
    v = world.vehicles[1]
    run(world, 1.0)
    upload(v, [(1, 7)])
    command(v, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    command(v, M.MAV_CMD_MISSION_START)
    out = run(world, 10.0)
    collisions = [e for e in world.events if e["event"] == "collision"]
    assert [(e["kind"], e["cell"]) for e in collisions] == [("uncharted", [1, 3])]  # (1, 4) continues it
    assert world.collisions == 1 and world.fish_collisions == {1: 1}
    texts = [r.msg.text for r in out if r.msg.get_type() == "STATUSTEXT" and r.msg.severity == M.MAV_SEVERITY_WARNING]
    assert texts == ["Collision: uncharted at 1,3"]


def test_two_fish_closer_than_half_a_cell_are_one_collision_in_each_count(tmp_path):
    world = make_world(tmp_path, """
        [[fish]]
        id = 1
        start = [1, 1]
        [[fish]]
        id = 2
        start = [1, 2]
    """)
    a, b = world.vehicles[1], world.vehicles[2]
    a.pose.east_m = b.pose.east_m - 0.4
    world.step(0.05)
    world.step(0.05)
    assert world.collisions == 1 and world.fish_collisions == {1: 1, 2: 1}
    assert sorted((e["fish"], e["other"]) for e in world.events if e["event"] == "collision") == [(1, 2), (2, 1)]


def test_the_sonar_sees_moving_obstacles_and_the_other_fish_but_not_itself(tmp_path):
    world = make_world(tmp_path, """
        [[moving]]
        cells = [[5, 5], [5, 8]]
        speed_mps = 1.0
        [[fish]]
        id = 1
        start = [1, 1]
        [[fish]]
        id = 2
        start = [1, 4]
    """)
    view = world.sonar_view(1, world.moving_cells())
    assert view[5, 5] and view[1, 4] and not view[1, 1] and view.sum() == 2
    for _ in range(20):  # 1 s at 1 m/s: the obstacle moved one cell east
        world.step(0.05)
    assert world.moving_cells() == [(5, 6)]
    assert np.argwhere(world.sonar_view(2, world.moving_cells())).tolist() == [[1, 1], [5, 6]]


def test_summary_reports_sim_time_collisions_and_each_fish(tmp_path):
    world = make_world(tmp_path, ONE_FISH)
    world.step(0.05)
    assert world.summary() == {
        "sim_time_s": 0.05, "unix_start_s": 1_700_000_000.0, "collisions": 0,
        "fish": {"1": {"final_cell": [1, 1], "distance_m": 0.0, "items_reached": 0, "collisions": 0}},
    }


@pytest.mark.parametrize("mode", [MODE_MANUAL, MODE_POSHOLD])
def test_other_modes_hold_position(tmp_path, mode):
    world = make_world(tmp_path, ONE_FISH)
    v = world.vehicles[1]
    command(v, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    command(v, M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode)
    run(world, 3.0)
    assert v.cell == (1, 1) and v.distance_m == 0.0


def test_do_change_speed_items_apply_on_the_way_and_a_trailing_one_completes_once(tmp_path):
    world = make_world(tmp_path, ONE_FISH)
    v = world.vehicles[1]
    run(world, 1.0)
    lat, lon = v.grid.cell_latlon((1, 3))
    items = [
        (M.MAV_FRAME_GLOBAL, M.MAV_CMD_NAV_WAYPOINT, 0.0, 0, 0),
        (M.MAV_FRAME_MISSION, M.MAV_CMD_DO_CHANGE_SPEED, 0.4, 0, 0),
        (M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_CMD_NAV_WAYPOINT, 0.0, round(lat * 1e7), round(lon * 1e7)),
        (M.MAV_FRAME_MISSION, M.MAV_CMD_DO_CHANGE_SPEED, 0.6, 0, 0),
    ]
    handle_message(v, LINK, stamp(M.MAVLink_mission_count_message(1, 1, len(items), 0)), 0.0)
    for seq, (frame, cmd, speed, x, y) in enumerate(items):
        msg = M.MAVLink_mission_item_int_message(1, 1, seq, frame, cmd, 0, 1, 1, speed, -1, 0, x, y, -2.0, 0)
        handle_message(v, LINK, stamp(msg), 0.0)
    command(v, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    command(v, M.MAV_CMD_MISSION_START)
    run(world, 0.5)
    speed_1, speed_2 = np.float32(0.4), np.float32(0.6)  # stored items hold float32, as the wire carries
    assert v.guidance.cruise_mps == speed_1 and v.pose.speed_mps <= speed_1
    run(world, 10.0)
    assert v.run is MissionRun.COMPLETE and v.guidance.cruise_mps == speed_2
    assert [e["event"] for e in world.events] == ["mode", "item_reached", "mission_complete"]


def test_a_waypoint_hold_time_keeps_the_fish_there_before_the_next_item(tmp_path):
    world = make_world(tmp_path, ONE_FISH)
    v = world.vehicles[1]
    run(world, 1.0)
    items = [(0.0, 0.0, 0.0), (*v.grid.cell_latlon((1, 3)), 4.0), (*v.grid.cell_latlon((1, 5)), 0.0)]
    handle_message(v, LINK, stamp(M.MAVLink_mission_count_message(v.id, 1, len(items), 0)), 0.0)
    for seq, (lat, lon, hold_s) in enumerate(items):
        msg = M.MAVLink_mission_item_int_message(v.id, 1, seq, 6, 16, 0, 1, hold_s, 0, 0, 0,
                                                 round(lat * 1e7), round(lon * 1e7), -2.0, 0)
        handle_message(v, LINK, stamp(msg), 0.0)
    command(v, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    command(v, M.MAV_CMD_MISSION_START)
    reached_at = {}
    for _ in range(300):  # 15 s
        for r in run(world, 0.05):
            if r.msg.get_type() == "MISSION_ITEM_REACHED":
                reached_at[r.msg.seq] = (v.t_s, v.cell)
        if 1 in reached_at and 2 not in reached_at and reached_at[1][0] < v.t_s < reached_at[1][0] + 4.0:
            assert v.cell == (1, 3) and v.pose.speed_mps == 0.0  # holding at item 1
    assert reached_at[1][1] == (1, 3) and reached_at[2][1] == (1, 5)
    # 2 m at 0.8 m/s after a 4 s hold: item 2 no earlier than 4 + 2 / 0.8 s after item 1
    assert reached_at[2][0] - reached_at[1][0] >= 4.0 + (2.0 - 0.5) / 0.8
