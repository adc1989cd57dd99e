"""VehicleLink against `mavfakes.FakeVehicle`, a TCP server thread speaking a few MAVLink messages."""

from __future__ import annotations

import contextlib
import socket
import threading
import time
from pathlib import Path

import pytest
from mavfakes import HOME, UNIX_START, FakeVehicle, until
from procs import Proc, free_port, free_port_base, python_module

from companion.grid import GridSpec
from companion.mavlink import connection
from companion.mavlink import MODE_AUTO, MODE_MANUAL, MODE_POSHOLD, mavlink, mavutil
from companion.mavlink.link import (
    LINK_LOST_S,
    STREAM_RATES_HZ,
    CommandLinkLost,
    CommandRejected,
    CommandSuperseded,
    CommandTimeout,
    LinkError,
    VehicleLink,
)
from companion.mavlink.mission import waypoint_items
from companion.mavlink.reader import ReaderLoop


@pytest.fixture
def vehicle():
    v = FakeVehicle()
    yield v
    v.close()


@pytest.fixture
def link(vehicle):
    with VehicleLink(vehicle.connection, sysid=vehicle.sysid) as lk:
        yield lk


# --------------------------------------------------------------------------
# Connecting, state
# --------------------------------------------------------------------------


def test_heartbeat_both_ways_and_rates_requested(vehicle, link):
    hb = link.wait_heartbeat(5.0)
    assert (hb.armed, hb.custom_mode, hb.mav_type) == (False, MODE_MANUAL, mavlink.MAV_TYPE_SUBMARINE)
    ours = until(lambda: vehicle.received_of("HEARTBEAT"), what="companion HEARTBEAT")[0]
    assert (ours.type, ours.autopilot, ours.get_srcSystem(), ours.get_srcComponent()) == (
        mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 255, 191,
    )  # fmt: skip
    expected = {msg_id: 1e6 / hz for msg_id, hz in STREAM_RATES_HZ.items()}
    until(lambda: vehicle.intervals == expected, what="SET_MESSAGE_INTERVAL for every stream")
    assert link.events.get(timeout=1.0).kind == "connected"


def test_position_valid_only_after_home():
    vehicle_ready_after = 1.0
    fake = FakeVehicle(origin_after_s=vehicle_ready_after)
    try:
        with VehicleLink(fake.connection, sysid=1) as lk:
            lk.wait_heartbeat(5.0)
            until(lambda: lk.state.position is not None, what="a position")
            assert (lk.position_valid, lk.state.home) == (False, None)
            state = lk.wait_position(10.0)
            assert fake.elapsed() >= vehicle_ready_after
            assert (state.home.lat, state.home.lon) == HOME
            assert state.position.depth_m == 2.0 and state.position.heading_deg == 90.0
            assert round(state.heading_deg, 3) == 10.0  # ATTITUDE yaw wins over hdg
            until(lambda: lk.state.local is not None, what="LOCAL_POSITION_NED")
            assert lk.state.local.down_m == 2.0
    finally:
        fake.close()


def test_wait_position_says_what_is_missing():
    fake = FakeVehicle(origin_after_s=None)
    try:
        with VehicleLink(fake.connection, sysid=1, name="fish 7") as lk:
            with pytest.raises(LinkError, match=r"fish 7: position not valid within 0.5 s \(no HOME_POSITION\)"):
                lk.wait_position(0.5)
    finally:
        fake.close()


def test_unknown_systems_and_garbage_are_counted_and_ignored(vehicle, link):
    link.wait_heartbeat(5.0)
    vehicle.send_foreign_heartbeat(sysid=99)
    vehicle.send_garbage()
    until(lambda: link.counters.foreign_system >= 1 and link.counters.bad_data >= 1, what="counted")
    assert link.state.custom_mode == MODE_MANUAL  # not the foreign heartbeat's 99
    stats = link.stats()
    assert stats["foreign_system"] == 1 and stats["bad_data"] >= 1


def test_fleet_clock_follows_a_fast_vehicle_clock():
    fake = FakeVehicle(speedup=10.0)
    try:
        with VehicleLink(fake.connection, sysid=1) as lk:
            until(lambda: lk.clock.rate != 1.0, timeout_s=5.0, what="a clock rate")
            vehicle_now = UNIX_START + 10.0 * fake.elapsed()
            assert abs(lk.clock.rate - 10.0) < 0.5
            assert abs(lk.fleet_time() - vehicle_now) < 1.0  # 0.1 s of wall-clock jitter, times 10
    finally:
        fake.close()


def test_obstacle_readings_come_with_the_pose(vehicle, link):
    link.wait_position(5.0)
    vehicle.send_obstacle([150, 1001, 300])
    reading = link.obstacles.get(timeout=2.0)
    assert reading.distances_cm[:4] == (150, 1001, 300, 65535) and len(reading.distances_cm) == 72
    assert (reading.increment_deg, reading.angle_offset_deg, reading.max_distance_cm) == (5.0, -10.0, 1000)
    assert reading.position is not None and reading.heading_deg is not None
    assert reading.fleet_time_s is not None and reading.fleet_time_s > UNIX_START


def test_every_position_is_handed_over_on_the_reader_thread_with_the_fleet_clock(vehicle):
    heard = []
    with VehicleLink(vehicle.connection, sysid=vehicle.sysid, on_position=lambda p, t: heard.append((p, t))):
        until(lambda: any(t is not None for _, t in heard), what="a position after the first SYSTEM_TIME")
        pos, fleet_s = next((p, t) for p, t in heard if t is not None)
        assert (pos.vn_mps, pos.ve_mps) == (0.5, 0.0)  # the fake swims north at 0.5 m/s
        assert pos.lon == pytest.approx(HOME[1], abs=1e-7) and HOME[0] <= pos.lat < HOME[0] + 1e-3
        assert UNIX_START < fleet_s < UNIX_START + vehicle.elapsed() + 1.0


# --------------------------------------------------------------------------
# Losing the link, reconnecting
# --------------------------------------------------------------------------


def test_link_lost_and_back_events_and_rates_asked_again(vehicle, link):
    link.wait_heartbeat(5.0)
    assert link.events.get(timeout=1.0).kind == "connected"
    until(lambda: len(vehicle.received_of("COMMAND_LONG")) >= len(STREAM_RATES_HZ), what="rate requests")
    vehicle.silent.set()
    silent_at = time.monotonic()
    lost = link.events.get(timeout=LINK_LOST_S + 2.0)
    assert lost.kind == "lost" and link.lost
    assert lost.time_s - silent_at >= LINK_LOST_S - 0.1
    before = len(vehicle.received_of("COMMAND_LONG"))
    vehicle.silent.clear()
    assert link.events.get(timeout=2.0).kind == "back" and not link.lost
    until(lambda: len(vehicle.received_of("COMMAND_LONG")) >= before + len(STREAM_RATES_HZ), what="rates again")


def test_reconnects_after_the_vehicle_drops_the_connection(vehicle, link):
    link.wait_heartbeat(5.0)
    vehicle.drop_client()
    until(lambda: link.counters.reconnects == 1, timeout_s=10.0, what="a reconnection")
    heard = link.state.last_heard
    until(lambda: link.state.last_heard > heard, what="messages after the reconnection")
    assert link.upload_mission(waypoint_items([(33.81, -118.39)], HOME, 2.0), timeout_s=5.0).ok


# --------------------------------------------------------------------------
# Many links on one reader loop
# --------------------------------------------------------------------------


@pytest.fixture
def two_vehicles():
    vehicles = [FakeVehicle(sysid=1), FakeVehicle(sysid=2)]
    yield vehicles
    for v in vehicles:
        v.close()


def test_links_sharing_a_reader_loop_are_all_read_on_its_one_thread(two_vehicles):
    loop = ReaderLoop("shared")
    threads: dict[int, set[str]] = {1: set(), 2: set()}
    try:
        links = [
            VehicleLink(v.connection, sysid=v.sysid, readers=loop,
                        on_position=lambda p, t, i=v.sysid: threads[i].add(threading.current_thread().name))
            for v in two_vehicles
        ]  # fmt: skip
        for lk in links:
            lk.wait_position(5.0)
        assert threads == {1: {"shared-reader"}, 2: {"shared-reader"}}
        links[0].close()  # the other link goes on being read
        heard = links[1].state.last_heard
        until(lambda: links[1].state.last_heard > heard, what="link 2 read after link 1 closed")
        assert links[1].upload_mission(waypoint_items([(33.81, -118.39)], HOME, 2.0), timeout_s=5.0).ok
        links[1].close()
    finally:
        loop.close()


def test_a_loop_held_up_by_one_links_handler_calls_no_other_link_silent(two_vehicles):
    loop = ReaderLoop("shared")
    hold, held = threading.Event(), []

    def slow(position, fleet_s):  # a handler held up once for longer than a loss takes
        if hold.is_set() and not held:
            held.append(time.monotonic())
            time.sleep(LINK_LOST_S + 1.0)

    try:
        first = VehicleLink(two_vehicles[0].connection, sysid=1, readers=loop)
        second = VehicleLink(two_vehicles[1].connection, sysid=2, readers=loop, on_position=slow)
        first.wait_position(5.0)
        second.wait_position(5.0)
        hold.set()
        until(lambda: held, what="the handler held up")
        until(lambda: first.state.last_heard > held[0] + LINK_LOST_S + 1.0, timeout_s=LINK_LOST_S + 5.0,
              what="link 1 read after the hold")
        # its input waited in the socket meanwhile: not silence
        assert (first.counters.lost, first.lost) == (0, False)
        for lk in (first, second):
            lk.close()
    finally:
        loop.close()


def test_an_upload_whose_thread_is_held_up_holds_up_no_other_link(two_vehicles, monkeypatch):
    loop = ReaderLoop("shared")
    release, uploader = threading.Event(), []
    send_all = connection.Connection.send_all

    def held_after_start(self, msgs):  # the upload's own thread waits its turn right after MISSION_COUNT
        send_all(self, msgs)
        if threading.current_thread() in uploader:
            release.wait(30.0)

    try:
        first, second = (VehicleLink(v.connection, sysid=v.sysid, readers=loop) for v in two_vehicles)
        first.wait_heartbeat(5.0)
        second.wait_heartbeat(5.0)
        result = []
        monkeypatch.setattr(connection.Connection, "send_all", held_after_start)
        thread = threading.Thread(target=lambda: result.append(first.upload_mission(
            waypoint_items([(33.81, -118.39)], HOME, 2.0), timeout_s=20.0)))
        uploader.append(thread)
        thread.start()
        until(lambda: two_vehicles[0].received_of("MISSION_COUNT"), what="the upload begun")
        heard = second.state.last_heard
        # the vehicle's requests meanwhile reach the reader, which must not wait for the held thread
        # (it holds the transfer's machine)
        until(lambda: second.state.last_heard > heard + 1.0, timeout_s=5.0, what="link 2 read for a second")
        release.set()
        thread.join(25.0)
        assert result and result[0].ok, result
        for lk in (first, second):
            lk.close()
    finally:
        release.set()
        loop.close()


def test_a_reconnection_that_hangs_holds_up_no_other_link(two_vehicles, monkeypatch):
    loop = ReaderLoop("shared")
    try:
        first, second = (VehicleLink(v.connection, sysid=v.sysid, readers=loop) for v in two_vehicles)
        first.wait_heartbeat(5.0)
        second.wait_heartbeat(5.0)
        release, attempts = threading.Event(), []
        connect = socket.create_connection

        def hanging(*args, **kwargs):  # a vehicle's end that does not answer, until released
            attempts.append(args)
            release.wait(30.0)
            return connect(*args, **kwargs)

        monkeypatch.setattr(connection.socket, "create_connection", hanging)
        two_vehicles[0].drop_client()
        until(lambda: attempts, what="a connection attempt")
        heard = second.state.last_heard
        until(lambda: second.state.last_heard > heard + 1.0, timeout_s=5.0, what="link 2 read for a second")
        assert second.upload_mission(waypoint_items([(33.81, -118.39)], HOME, 2.0), timeout_s=5.0).ok
        assert first.counters.reconnects == 0
        release.set()
        until(lambda: first.counters.reconnects == 1, timeout_s=10.0, what="link 1 connected again")
        for lk in (first, second):
            lk.close()
    finally:
        loop.close()


def test_open_error_names_the_fish_and_connection():
    port = free_port()
    with pytest.raises(LinkError, match=rf"fish 3: cannot open tcp:127.0.0.1:{port}"):
        VehicleLink(f"tcp:127.0.0.1:{port}", sysid=3, connect_retries=0)


def test_signing_key_must_be_32_bytes(vehicle):
    with pytest.raises(ValueError, match="signing key must be 32 bytes, not 5"):
        VehicleLink(vehicle.connection, sysid=1, signing_key=b"short")


# --------------------------------------------------------------------------
# Missions
# --------------------------------------------------------------------------


def test_upload_then_download_20_waypoints(vehicle, link):
    link.wait_heartbeat(5.0)
    items = waypoint_items([(HOME[0] - 1e-5 * i, HOME[1] + 1e-5 * i) for i in range(1, 21)], HOME, 2.0)
    result = link.check_upload(link.upload_mission(items, timeout_s=10.0))
    assert (result.ok, result.error, result.retries, result.verified) == (True, None, 0, False)
    assert result.elapsed_s < 2.0
    held = link.download_mission(timeout_s=10.0)
    assert len(held) == 21 and held[0] == vehicle.mission.home
    assert all(a.matches(b) for a, b in zip(items[1:], held[1:]))
    assert [i.frame for i in held[1:]] == [mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT] * 20


def test_upload_to_a_silent_vehicle_times_out(vehicle, link):
    link.wait_heartbeat(5.0)
    vehicle.silent.set()
    result = link.upload_mission(waypoint_items([(33.81, -118.39)], HOME, 2.0), timeout_s=0.6)
    assert (result.ok, result.error) == (False, "timeout")
    assert 0.6 <= result.elapsed_s < 1.0
    with pytest.raises(Exception, match=r"fish 1: mission upload failed: timeout after 0\.6"):
        link.check_upload(result)


def test_operations_on_a_closed_link_raise(vehicle):
    lk = VehicleLink(vehicle.connection, sysid=1)
    lk.close()
    with pytest.raises(LinkError, match="fish 1: link is closed"):
        lk.upload_mission([], timeout_s=1.0)


# --------------------------------------------------------------------------
# Commands
# --------------------------------------------------------------------------


def test_arm_auto_until_accepted_and_start():
    fake = FakeVehicle(origin_after_s=1.2)
    try:
        with VehicleLink(fake.connection, sysid=1) as lk:
            lk.wait_heartbeat(5.0)
            lk.arm()
            attempts = lk.set_mode_until_accepted(MODE_AUTO, timeout_s=10.0)
            assert attempts >= 2 and fake.custom_mode == MODE_AUTO and fake.elapsed() >= 1.2
            lk.start_mission()
            until(lambda: lk.state.armed and lk.state.custom_mode == MODE_AUTO, what="armed in AUTO")
    finally:
        fake.close()


def test_brake_asks_for_poshold_once_and_does_not_wait(vehicle, link):
    link.wait_heartbeat(5.0)
    vehicle.custom_mode = MODE_AUTO
    link.brake()  # returns at once: the guard thread must not wait for the vehicle
    # heard in a HEARTBEAT: the vehicle sent the brake's ACK before it, so the link has read that too
    until(lambda: link.state.heartbeat.custom_mode == MODE_POSHOLD, what="POSHOLD")
    link.set_mode(MODE_AUTO)  # the ack of the brake, read and unclaimed, does not answer a later command
    assert vehicle.custom_mode == MODE_AUTO


def test_a_brake_ends_a_setting_off_so_that_auto_is_not_sent_again(monkeypatch):
    vehicle = FakeVehicle(drop_commands={mavlink.MAV_CMD_DO_SET_MODE: 1})  # the first AUTO is lost
    answer = vehicle._command

    def poshold_unanswered(msg):  # the brake is applied, its COMMAND_ACK lost on the way
        if msg.command == mavlink.MAV_CMD_DO_SET_MODE and int(msg.param2) == MODE_POSHOLD:
            vehicle.custom_mode = MODE_POSHOLD
        else:
            answer(msg)

    monkeypatch.setattr(vehicle, "_command", poshold_unanswered)
    modes = lambda: [int(m.param2) for m in vehicle.received_of("COMMAND_LONG")  # noqa: E731
                     if m.command == mavlink.MAV_CMD_DO_SET_MODE]
    try:
        with VehicleLink(vehicle.connection, sysid=vehicle.sysid) as link:
            link.wait_heartbeat(5.0)
            raised = []

            def set_off():
                try:
                    with link.setting_off():
                        link.set_mode(MODE_AUTO)
                except LinkError as exc:
                    raised.append(exc)

            thread = threading.Thread(target=set_off)
            thread.start()
            until(lambda: modes() == [MODE_AUTO], what="AUTO sent")
            link.brake()  # the guard, while the AUTO waits for its answer
            thread.join(10.0)
            assert [type(e) for e in raised] == [CommandSuperseded], raised
            assert "fish 1: braked while setting off: MAV_CMD_DO_SET_MODE not sent" in str(raised[0])
            # its resend, a second after the first, would have set the vehicle off again
            assert (modes(), vehicle.custom_mode) == ([MODE_AUTO, MODE_POSHOLD], MODE_POSHOLD)
            link.set_mode(MODE_AUTO)  # outside a setting off, a command goes as before
            assert vehicle.custom_mode == MODE_AUTO
    finally:
        vehicle.close()


def test_command_rejected_names_fish_and_result(vehicle, link):
    link.wait_heartbeat(5.0)
    with pytest.raises(CommandRejected, match="fish 1: mission start rejected with MAV_RESULT_FAILED") as err:
        link.start_mission()  # not armed
    assert err.value.result == mavlink.MAV_RESULT_FAILED


def test_command_resent_with_rising_confirmation_until_acked():
    fake = FakeVehicle(drop_commands={mavlink.MAV_CMD_COMPONENT_ARM_DISARM: 2})
    try:
        with VehicleLink(fake.connection, sysid=1) as lk:
            lk.wait_heartbeat(5.0)
            assert lk.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, [1], timeout_s=0.3) == 0
            arms = [m for m in fake.received_of("COMMAND_LONG") if m.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM]
            assert [m.confirmation for m in arms] == [0, 1, 2]
    finally:
        fake.close()


def test_command_timeout_when_nobody_answers(vehicle, link):
    link.wait_heartbeat(5.0)
    vehicle.silent.set()
    with pytest.raises(CommandTimeout, match="fish 1: no COMMAND_ACK for MAV_CMD_COMPONENT_ARM_DISARM after 2 attempts"):
        link.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, [1], retries=1, timeout_s=0.2)


def test_a_command_waiting_when_the_link_goes_lost_gives_up_then_and_not_after_its_retries(vehicle, link):
    link.wait_heartbeat(5.0)
    vehicle.silent.set()
    silent_at = time.monotonic()
    with pytest.raises(CommandLinkLost, match="fish 1: link lost while waiting for the COMMAND_ACK for MAV_CMD_DO_SET_MODE"):
        link.command_long(mavlink.MAV_CMD_DO_SET_MODE, [1, MODE_POSHOLD], retries=20, timeout_s=1.0)
    gave_up_after = time.monotonic() - silent_at
    assert link.lost
    # the loss is declared LINK_LOST_S after the last message heard; 20 retries would have taken 21 s
    assert LINK_LOST_S - 0.5 <= gave_up_after < LINK_LOST_S + 2.0


def test_a_mode_change_on_a_lost_link_is_sent_once_and_not_retried(vehicle, link):
    link.wait_heartbeat(5.0)
    vehicle.silent.set()
    until(lambda: link.lost, timeout_s=LINK_LOST_S + 2.0, what="the link lost")
    c = link.counters
    others_before = c.sent - c.heartbeats_sent  # while lost the link sends nothing but its heartbeat
    with pytest.raises(CommandLinkLost, match="MAV_CMD_DO_SET_MODE"):
        link.set_mode_until_accepted(MODE_POSHOLD, timeout_s=10.0)
    assert c.sent - c.heartbeats_sent - others_before == 1


def test_set_current_falls_back_to_mission_set_current(vehicle, link):
    link.wait_heartbeat(5.0)
    link.set_current(3)
    assert link.state.mission_current == 3
    assert vehicle.received_of("MISSION_SET_CURRENT")[0].seq == 3


def test_set_current_acknowledged_makes_the_item_current_whatever_the_last_report_said():
    fake = FakeVehicle(set_current_command=True)
    fake.mission_current = 7  # the old mission's item, reported once more just before the command is handled
    try:
        with VehicleLink(fake.connection, sysid=1) as lk:
            lk.wait_heartbeat(5.0)
            lk.set_current(1)
            assert lk.state.mission_current == 1 and fake.mission_current == 1
            assert fake.received_of("MISSION_SET_CURRENT") == []
    finally:
        fake.close()


# --------------------------------------------------------------------------
# Against the real emulator (python -m sitl)
# --------------------------------------------------------------------------

ROOT = Path(__file__).resolve().parent.parent
OPEN10 = ROOT / "config" / "scenarios" / "open10.toml"
LOSS30 = ROOT / "tests" / "data" / "link_loss30.toml"
OPEN10_GRID = GridSpec(rows=10, cols=10, cell_m=1.0, origin_lat=33.8103, origin_lon=-118.3939)


@contextlib.contextmanager
def emulator(scenario: Path, speedup: float = 1.0):
    """Run ``python -m sitl`` on a free port; yield the connection string of fish 1."""
    base = free_port_base(1)
    args = python_module("sitl", "--scenario", str(scenario), "--base-port", str(base), "--speedup", str(speedup))
    with Proc(args, name="sitl") as proc:
        proc.wait_for("shoal-sitl ready", timeout_s=60.0)
        yield f"tcp:127.0.0.1:{base}"


def twenty_waypoints(home) -> list:
    """A home placeholder and 20 cell centres of the open 10 x 10 water."""
    cells = [(1 + i % 8, 1 + 3 * (i // 8)) for i in range(20)]
    return waypoint_items([OPEN10_GRID.cell_latlon(c) for c in cells], (home.lat, home.lon), depth_m=2.0)


@pytest.fixture(scope="module")
def sitl_open10():
    with emulator(OPEN10) as conn:
        yield conn


@pytest.mark.slow
def test_sitl_connect_position_upload_download_and_start(sitl_open10):
    with VehicleLink(sitl_open10, sysid=1) as lk:
        hb = lk.wait_heartbeat(10.0)
        assert (hb.mav_type, hb.armed) == (mavlink.MAV_TYPE_SUBMARINE, False)
        state = lk.wait_position(30.0)
        assert OPEN10_GRID.latlon_to_cell(state.position.lat, state.position.lon) == (1, 1)
        assert state.position.depth_m == pytest.approx(2.0, abs=0.5)
        items = twenty_waypoints(state.home)
        result = lk.check_upload(lk.upload_mission(items, timeout_s=10.0))
        assert (result.ok, result.retries) == (True, 0)
        held = lk.download_mission(timeout_s=10.0)
        assert len(held) == 21 and (held[0].lat, held[0].lon) == (state.home.lat, state.home.lon)
        assert all(a.matches(b) for a, b in zip(items[1:], held[1:]))
        lk.arm()
        lk.set_mode_until_accepted(MODE_AUTO, timeout_s=20.0)
        lk.start_mission()
        until(lambda: lk.state.armed and lk.state.custom_mode == MODE_AUTO, what="armed in AUTO")
        until(lambda: (lk.state.mission_current or 0) >= 2, timeout_s=20.0, what="the fish swimming the mission")
        assert lk.fleet_time() == pytest.approx(time.time(), abs=5.0)
        assert lk.counters.bad_data == 0 and lk.counters.foreign_system == 0


@pytest.mark.slow
def test_sitl_upload_of_20_waypoints_under_30_percent_loss():
    with emulator(LOSS30) as conn, VehicleLink(conn, sysid=1) as lk:
        state = lk.wait_position(60.0)
        items = twenty_waypoints(state.home)
        result = lk.upload_mission(items, timeout_s=60.0)
        assert (result.ok, result.error) == (True, None)
        assert result.retries > 0  # the loss was real
        held = lk.download_mission(timeout_s=60.0)
        assert all(a.matches(b) for a, b in zip(items[1:], held[1:])) and len(held) == 21


# --------------------------------------------------------------------------
# Signing, other transports
# --------------------------------------------------------------------------


def test_signing_key_signs_outgoing_and_refuses_other_keys():
    key = bytes(range(32))
    fake = FakeVehicle(signing_key=key)
    try:
        with VehicleLink(fake.connection, sysid=1, signing_key=key) as lk:
            lk.wait_heartbeat(5.0)
            ours = until(lambda: fake.received_of("HEARTBEAT"), what="a signed companion HEARTBEAT")
            assert ours[0].get_signed()
        with VehicleLink(fake.connection, sysid=1, signing_key=bytes(32)) as wrong:
            with pytest.raises(LinkError, match="no HEARTBEAT"):
                wrong.wait_heartbeat(1.0)
            assert wrong.counters.bad_data > 0
    finally:
        fake.close()


def test_udpin_connection_string():
    port = free_port()
    with VehicleLink(f"udpin:127.0.0.1:{port}", sysid=4) as lk:
        vehicle = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=4, source_component=1)
        try:
            def beat():
                vehicle.mav.heartbeat_send(mavlink.MAV_TYPE_SUBMARINE, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 19, 3)
                return lk.state.heartbeat

            assert until(beat, what="a HEARTBEAT over UDP").custom_mode == 19
            reply = until(lambda: vehicle.recv_match(type="HEARTBEAT"), what="the companion's HEARTBEAT back")
            assert reply.type == mavlink.MAV_TYPE_ONBOARD_CONTROLLER
        finally:
            vehicle.close()
