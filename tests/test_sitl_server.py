"""The emulator as a ground station sees it: `python -m sitl` in a subprocess, plain pymavlink over TCP.

Every test starts its own emulator on free ports at a speed-up, polls with
deadlines (never sleeps to synchronise) and stops it at the end. Rates are
counted over a window of *sim* time (time_boot_ms), not wall time.
"""

from __future__ import annotations

import json
import math
import os
import signal
import textwrap
import time
from pathlib import Path

import pytest
from procs import ROOT, Proc, free_port_base, python_module

from companion.grid import GridSpec
from companion.mavlink import MODE_AUTO, frame_meaning, mavlink, mavutil
from companion.mavlink.mission import (
    Endpoints,
    MissionDownload,
    MissionUpload,
    waypoint_items,
)

pytestmark = pytest.mark.slow

SPEEDUP = 10.0
OPEN10 = ROOT / "config/scenarios/open10.toml"
GRID10 = GridSpec(rows=10, cols=10, cell_m=1.0, origin_lat=33.8103, origin_lon=-118.3939)

SCENARIO_HEAD = """
[grid]
rows = 10
cols = 10
cell_m = 1.0
origin = [33.8103, -118.3939]
depth_m = 2.0
"""


# --------------------------------------------------------------------------
# Helpers: an emulator process and a pymavlink ground station
# --------------------------------------------------------------------------


class Emulator:
    """`python -m sitl` on free ports; `stop()` ends it with SIGTERM and returns the exit code."""

    def __init__(self, scenario: Path, fish: int = 1, speedup: float = SPEEDUP, extra: tuple = (), env=None):
        self.base = free_port_base(fish)
        args = ["--scenario", str(scenario), "--speedup", str(speedup), "--base-port", str(self.base), *extra]
        self.proc = Proc(python_module("sitl", *args), name="sitl", env=env)
        self.proc.wait_for("shoal-sitl ready", timeout_s=30)

    def port(self, fish_id: int = 1) -> int:
        return self.base + 10 * (fish_id - 1)

    def stop(self) -> int:
        return self.proc.stop()


class Ground:
    """A pymavlink ground station connected to one fish."""

    def __init__(self, port: int, sysid: int = 1):
        self.sysid = sysid
        self.conn = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=255, source_component=190)
        self.mav = self.conn.mav

    def recv(self, kind, timeout_s: float = 10.0, cond=None):
        """The next message of a type (or list of types) from our fish that satisfies ``cond``; fail at the deadline."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            msg = self.conn.recv_match(type=kind, blocking=True, timeout=max(0.01, deadline - time.monotonic()))
            if msg is not None and msg.get_srcSystem() == self.sysid and (cond is None or cond(msg)):
                return msg
        raise AssertionError(f"no {kind} within {timeout_s} s")

    def command(self, command: int, *params: float, timeout_s: float = 5.0):
        p = list(params) + [0.0] * (7 - len(params))
        self.mav.command_long_send(self.sysid, 1, command, 0, *p)
        return self.recv("COMMAND_ACK", timeout_s, cond=lambda m: m.command == command)

    def command_until_accepted(self, command: int, *params: float, timeout_s: float = 20.0):
        """Repeat a command until it is accepted (AUTO is refused until the EKF has an origin)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            ack = self.command(command, *params)
            if ack.result == mavlink.MAV_RESULT_ACCEPTED:
                return ack
            self.recv("HEARTBEAT")  # wait one heartbeat (0.1 s wall at speed-up 10) before retrying
        raise AssertionError(f"command {command} not accepted within {timeout_s} s")

    def upload(self, items, timeout_s: float = 20.0):
        """Upload with shoal's own retrying uploader (companion.mavlink.mission); returns it when done."""
        return self._drive(MissionUpload(items, Endpoints(self.sysid, own_component=190)), timeout_s)

    def download(self, timeout_s: float = 20.0):
        return self._drive(MissionDownload(Endpoints(self.sysid, own_component=190)), timeout_s).items

    def _drive(self, transfer, timeout_s: float):
        for msg in transfer.start(time.monotonic()):
            self.mav.send(msg)
        deadline = time.monotonic() + timeout_s
        while not transfer.done and time.monotonic() < deadline:
            msg = self.conn.recv_match(blocking=True, timeout=0.02)
            now = time.monotonic()
            out = transfer.on_message(msg, now) if msg is not None else []
            for m in out + transfer.poll(now):
                self.mav.send(m)
        assert transfer.ok, f"transfer failed: {transfer.error} (state {transfer.state.name})"
        return transfer

    def count_in_window(self, kinds: list[str], window_ms: int, settle_ms: int = 0) -> dict[str, int]:
        """Count messages in a window of sim time that starts ``settle_ms`` after the next SYSTEM_TIME.

        Messages without a time (HEARTBEAT) take the time of the timed message before them
        (one fish's stream is in order).
        """
        first = self.recv("SYSTEM_TIME").time_boot_ms + settle_ms
        counts = dict.fromkeys(kinds, 0)
        t = first - settle_ms
        while True:
            msg = self.recv(kinds + ["SYSTEM_TIME"])
            t = getattr(msg, "time_boot_ms", t)
            if t >= first + window_ms and msg.get_type() == "SYSTEM_TIME":
                return counts
            if msg.get_type() in counts and first <= t < first + window_ms:
                counts[msg.get_type()] += 1

    def close(self) -> None:
        self.conn.close()


@pytest.fixture
def emulator(request):
    started = []

    def start(scenario: Path = OPEN10, **kw) -> Emulator:
        emu = Emulator(scenario, **kw)
        started.append(emu)
        return emu

    yield start
    for emu in started:
        emu.stop()


@pytest.fixture
def ground():
    opened = []

    def connect(port: int, sysid: int = 1) -> Ground:
        g = Ground(port, sysid)
        opened.append(g)
        return g

    yield connect
    for g in opened:
        g.close()


def scenario_file(tmp_path: Path, body: str, name: str = "scenario.toml") -> Path:
    path = tmp_path / name
    path.write_text(SCENARIO_HEAD + textwrap.dedent(body), encoding="utf-8")
    return path


def cell_waypoints(cells, depth_m: float = 2.0):
    home = GRID10.cell_latlon((0, 0))
    return waypoint_items([GRID10.cell_latlon(c) for c in cells], home=home, depth_m=depth_m)


# --------------------------------------------------------------------------
# Telemetry
# --------------------------------------------------------------------------


def test_heartbeat_identifies_an_ardusub_vehicle_and_shows_arming(emulator, ground):
    g = ground(emulator().port())
    hb = g.recv("HEARTBEAT")
    assert (hb.type, hb.autopilot, hb.get_srcSystem(), hb.get_srcComponent()) == (
        mavlink.MAV_TYPE_SUBMARINE, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 1, 1)
    assert hb.custom_mode == 19  # MANUAL
    assert hb.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert g.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == mavlink.MAV_RESULT_ACCEPTED
    armed = g.recv("HEARTBEAT", cond=lambda m: m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
    assert armed.system_status == mavlink.MAV_STATE_ACTIVE
    assert g.command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 16).result == 0
    assert g.recv("HEARTBEAT", cond=lambda m: m.custom_mode == 16).custom_mode == 16


def test_position_streams_at_their_rates_and_asked_rates_outlive_the_connection(emulator, ground):
    emu = emulator()
    g = ground(emu.port())
    g.recv("LOCAL_POSITION_NED", timeout_s=15)  # the EKF has an origin
    counts = g.count_in_window(["GLOBAL_POSITION_INT", "LOCAL_POSITION_NED", "HEARTBEAT"], window_ms=10_000)
    assert 39 <= counts["GLOBAL_POSITION_INT"] <= 41  # 4 Hz
    assert 39 <= counts["LOCAL_POSITION_NED"] <= 41
    assert 9 <= counts["HEARTBEAT"] <= 11  # 1 Hz
    ack = g.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 100_000)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED
    g.close()
    g2 = ground(emu.port())
    counts = g2.count_in_window(["GLOBAL_POSITION_INT"], window_ms=5_000)
    assert 49 <= counts["GLOBAL_POSITION_INT"] <= 51  # 10 Hz, asked for on the previous connection


def test_position_is_invalid_until_the_ekf_origin_then_home_and_system_time(emulator, ground, tmp_path):
    emu = emulator(scenario_file(tmp_path, """
        [[fish]]
        id = 1
        start = [2, 3]
        [sim]
        ekf_origin_delay_s = 4.0
    """))
    g = ground(emu.port())
    early = g.recv("GLOBAL_POSITION_INT")
    if early.time_boot_ms < 3500:
        assert (early.lat, early.lon) == (0, 0)
        assert g.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_HOME_POSITION).result == mavlink.MAV_RESULT_FAILED
    first_local = g.recv("LOCAL_POSITION_NED", timeout_s=15)
    assert first_local.time_boot_ms >= 4000
    assert g.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_HOME_POSITION).result == 0
    home = g.recv("HOME_POSITION")
    lat, lon = GRID10.cell_latlon((2, 3))
    assert (home.latitude, home.longitude, home.altitude) == (round(lat * 1e7), round(lon * 1e7), 0)
    pos = g.recv("GLOBAL_POSITION_INT", cond=lambda m: m.lat != 0)
    assert (pos.lat, pos.lon, pos.relative_alt) == (round(lat * 1e7), round(lon * 1e7), -2000)
    t1, t2 = g.recv("SYSTEM_TIME"), g.recv("SYSTEM_TIME")
    assert t2.time_boot_ms - t1.time_boot_ms == 1000
    assert t2.time_unix_usec - t1.time_unix_usec == 1_000_000  # sim UNIX time runs with sim time
    assert abs(t1.time_unix_usec / 1e6 - time.time()) < 120


def test_two_clients_at_once_both_get_telemetry_and_garbage_harms_no_one(emulator, ground):
    emu = emulator()
    a, b = ground(emu.port()), ground(emu.port())
    # Not MAVLink, with false start markers (a bogus header swallows up to 263 bytes, hence the padding).
    a.conn.write(b"\xfd\x09garbage\x00\xfe\xff" * 20 + bytes(300))
    for g in (a, b):
        assert g.recv("HEARTBEAT").type == mavlink.MAV_TYPE_SUBMARINE
        assert g.recv("GLOBAL_POSITION_INT") is not None
    assert a.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == mavlink.MAV_RESULT_ACCEPTED
    assert b.recv("HEARTBEAT", cond=lambda m: m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)


def test_parameters_list_read_and_set(emulator, ground):
    g = ground(emulator().port())
    g.mav.param_request_list_send(1, 1)
    first = g.recv("PARAM_VALUE")
    names = {first.param_id}
    while len(names) < first.param_count:
        names.add(g.recv("PARAM_VALUE").param_id)
    assert {"SYSID_THISMAV", "WPNAV_SPEED", "WPNAV_RADIUS", "SHL_SONAR_RANGE"} <= names
    g.mav.param_set_send(1, 1, b"WPNAV_SPEED", 50.0, mavlink.MAV_PARAM_TYPE_REAL32)
    assert g.recv("PARAM_VALUE", cond=lambda m: m.param_id == "WPNAV_SPEED").param_value == 50.0
    g.mav.param_request_read_send(1, 1, b"SYSID_THISMAV", -1)
    assert g.recv("PARAM_VALUE", cond=lambda m: m.param_id == "SYSID_THISMAV").param_value == 1.0


# --------------------------------------------------------------------------
# Missions
# --------------------------------------------------------------------------


def test_upload_then_download_gives_the_same_items_with_home_at_seq_0(emulator, ground):
    g = ground(emulator().port())
    sent = cell_waypoints([(1, 5), (5, 5), (5, 2)], depth_m=1.5)
    g.upload(sent)
    held = g.download()
    assert len(held) == len(sent)
    assert (held[0].frame, held[0].command) == (mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_CMD_NAV_WAYPOINT)
    for a, b in zip(sent[1:], held[1:]):
        assert frame_meaning(b.frame) == frame_meaning(a.frame) and b.frame == mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT
        assert (b.command, b.x, b.y, b.z, b.autocontinue) == (a.command, a.x, a.y, a.z, a.autocontinue)


def test_armed_in_auto_the_fish_reaches_every_waypoint_and_holds(emulator, ground, tmp_path):
    emu = emulator(extra=("--summary", str(tmp_path / "summary.json")))
    g = ground(emu.port())
    cells = [(1, 4), (4, 4), (4, 1)]
    g.upload(cell_waypoints(cells))
    assert g.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == mavlink.MAV_RESULT_ACCEPTED
    g.command_until_accepted(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MODE_AUTO)
    reached = [g.recv("MISSION_ITEM_REACHED", timeout_s=20).seq for _ in cells]
    assert reached == [1, 2, 3]
    current = g.recv("MISSION_CURRENT", cond=lambda m: m.mission_state == mavlink.MISSION_STATE_COMPLETE)
    assert (current.seq, current.total) == (3, 3)
    end = g.recv("GLOBAL_POSITION_INT")
    assert GRID10.latlon_to_cell(end.lat / 1e7, end.lon / 1e7) == (4, 1)
    assert emu.stop() == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    fish = summary["fish"]["1"]
    assert (summary["collisions"], fish["final_cell"], fish["items_reached"]) == (0, [4, 1], 3)
    # 3 + 3 + 3 m of segments, less up to 0.25 m (the acceptance radius) at each of the three waypoints
    assert 8.2 <= fish["distance_m"] <= 9.2


def test_a_bad_item_or_an_abandoned_upload_leaves_the_old_mission(emulator, ground, tmp_path):
    emu = emulator(scenario_file(tmp_path, """
        [[fish]]
        id = 1
        start = [1, 1]
        [mission]
        upload_timeout_s = 1.0
    """))
    g = ground(emu.port())
    old = cell_waypoints([(1, 5), (5, 5)])
    g.upload(old)
    # a bad item: a waypoint in a local frame
    g.mav.mission_count_send(1, 1, 3, 0)
    assert g.recv("MISSION_REQUEST").seq == 0
    g.mav.send(old[0].to_msg(1, 1, seq=0))
    assert g.recv("MISSION_REQUEST").seq == 1
    g.mav.mission_item_int_send(1, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, 16, 0, 1, 0, 0, 0, 0, 0, 0, -2.0)
    assert g.recv("MISSION_ACK").type == mavlink.MAV_MISSION_UNSUPPORTED_FRAME
    assert [i.y for i in g.download()[1:]] == [i.y for i in old[1:]]
    # an abandoned upload: the vehicle asks again, then gives up
    g.mav.mission_count_send(1, 1, 5, 0)
    assert g.recv("MISSION_REQUEST").seq == 0
    assert g.recv("MISSION_REQUEST").seq == 0  # re-requested after REQUEST_RETRY_S
    assert g.recv("MISSION_ACK", timeout_s=5).type == mavlink.MAV_MISSION_OPERATION_CANCELLED
    assert [i.y for i in g.download()[1:]] == [i.y for i in old[1:]]


def test_a_retrying_uploader_completes_a_20_item_mission_under_30_percent_loss(emulator, ground, tmp_path):
    emu = emulator(scenario_file(tmp_path, """
        [[fish]]
        id = 1
        start = [1, 1]
        [link]
        loss = 0.3
        seed = 7
    """))
    g = ground(emu.port())
    cells = [(r, c) for r in (2, 6) for c in range(10)][:20]
    sent = cell_waypoints(cells)
    up = g.upload(sent, timeout_s=60)
    assert up.ok and len(sent) == 21
    held = g.download(timeout_s=60)
    assert all(a.matches(b) for a, b in zip(sent[1:], held[1:])) and len(held) == 21


# --------------------------------------------------------------------------
# Sonar, collisions, ground truth
# --------------------------------------------------------------------------


def test_sonar_sees_one_obstacle_at_its_bearing_and_range(emulator, ground, tmp_path):
    # Fish at the centre of (5, 1) facing east; obstacle (5, 4): its west face is 2.5 m ahead.
    # 24 sectors of 5 deg over 120 deg, sector i at -57.5 + 5 i deg. Sectors 10..13 (-7.5, -2.5,
    # +2.5, +7.5 deg) stay in row 5 up to col 4: 2.5 / cos(7.5 deg) = 2.5216 -> 253 cm,
    # 2.5 / cos(2.5 deg) = 2.5024 -> 251 cm (rounded up: the return point is inside the
    # obstacle cell); at 12.5 deg a ray leaves row 5 at 2.26 m: nothing.
    emu = emulator(scenario_file(tmp_path, """
        [obstacles]
        cells = [[5, 4]]
        [[fish]]
        id = 1
        start = [5, 1]
        heading_deg = 90.0
        sonar = { range_m = 5.0, fov_deg = 120.0, sectors = 24, min_m = 0.1 }
    """))
    g = ground(emu.port())
    od = g.recv("OBSTACLE_DISTANCE")
    expected = [501] * 24 + [65535] * 48
    expected[10:14] = [253, 251, 251, 253]
    assert list(od.distances) == expected
    assert (od.frame, od.sensor_type, od.min_distance, od.max_distance) == (
        mavlink.MAV_FRAME_BODY_FRD, mavlink.MAV_DISTANCE_SENSOR_ULTRASOUND, 10, 500)
    assert (od.increment_f, od.angle_offset, od.increment) == (5.0, -57.5, 5)


def test_swimming_through_an_uncharted_obstacle_is_one_collision_in_log_summary_and_statustext(emulator, ground, tmp_path):
    scenario = scenario_file(tmp_path, """
        [[uncharted]]
        cells = [[1, 4]]
        [[fish]]
        id = 1
        start = [1, 1]
        heading_deg = 90.0
    """)
    log_path, summary_path = tmp_path / "truth.jsonl", tmp_path / "summary.json"
    emu = emulator(scenario, extra=("--log", str(log_path), "--summary", str(summary_path)))
    g = ground(emu.port())
    g.upload(cell_waypoints([(1, 7)]))
    g.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    g.command_until_accepted(mavlink.MAV_CMD_MISSION_START, 0, 0)
    warning = g.recv("STATUSTEXT", timeout_s=20, cond=lambda m: m.severity == mavlink.MAV_SEVERITY_WARNING)
    assert warning.text == "Collision: uncharted at 1,4"
    assert g.recv("MISSION_ITEM_REACHED", timeout_s=20).seq == 1
    assert emu.stop() == 0
    summary = json.loads(summary_path.read_text())
    assert summary["collisions"] == 1 and summary["fish"]["1"]["collisions"] == 1
    records = [json.loads(line) for line in log_path.read_text().splitlines()]
    events = [r for r in records if "event" in r]
    assert [(e["event"], e.get("kind")) for e in events if e["event"] == "collision"] == [("collision", "uncharted")]
    assert any(e["event"] == "mission_complete" for e in events)
    assert [(e["mode"], e.get("seq")) for e in events if e["event"] == "mode"][-1] == ("AUTO", 1)  # the mission start
    ticks = [r for r in records if "event" not in r]
    assert set(ticks[0]) == {"t", "fish", "north", "east", "depth", "row", "col", "lat", "lon", "heading"}
    assert math.isclose(ticks[1]["t"] - ticks[0]["t"], 0.1, abs_tol=1e-6)  # decimated to 10 Hz sim


def test_a_bad_scenario_is_one_line_naming_the_file_and_field_and_exit_code_2(tmp_path):
    bad = scenario_file(tmp_path, """
        [[fish]]
        id = 1
        start = [1, 12]
    """, name="bad.toml")
    proc = Proc(python_module("sitl", "--scenario", str(bad)), name="sitl")
    try:
        assert proc.popen.wait(30) == 2
    finally:
        proc.stop()
    lines = [ln for ln in proc.lines if ln.strip()]
    assert len(lines) == 1 and "bad.toml: fish[0].start" in lines[0] and "off the 10 x 10 grid" in lines[0]


# --------------------------------------------------------------------------
# Fleet, link faults, signals
# --------------------------------------------------------------------------


def test_paper30_serves_three_fish_each_on_its_port_with_its_sysid(emulator, ground):
    emu = emulator(ROOT / "config/scenarios/paper30.toml", fish=3)
    assert emu.proc.wait_for("shoal-sitl ready") == (
        f"shoal-sitl ready fish=1:{emu.port(1)},2:{emu.port(2)},3:{emu.port(3)}")
    for fid in (1, 2, 3):
        hb = ground(emu.port(fid), sysid=fid).recv("HEARTBEAT")
        assert (hb.get_srcSystem(), hb.type) == (fid, mavlink.MAV_TYPE_SUBMARINE)


def test_a_silent_fish_sends_nothing_and_ignores_commands_in_its_window(emulator, ground, tmp_path):
    emu = emulator(scenario_file(tmp_path, """
        [[fish]]
        id = 1
        start = [1, 1]
        [link]
        silent = [[1, 2.0, 5.0]]
    """))
    g = ground(emu.port())
    times = []
    while not times or times[-1] < 6000:
        times.append(g.recv("GLOBAL_POSITION_INT").time_boot_ms)
    assert not [t for t in times if 2000 <= t < 5000]
    assert max(b - a for a, b in zip(times, times[1:])) == 3250  # 1750 ms, then 5000 ms


def test_latency_delays_each_direction(emulator, ground, tmp_path):
    emu = emulator(scenario_file(tmp_path, """
        [[fish]]
        id = 1
        start = [1, 1]
        [link]
        latency_ms = 150
    """))
    g = ground(emu.port())
    g.recv("HEARTBEAT")
    t0 = time.monotonic()
    g.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert time.monotonic() - t0 >= 0.3  # 150 ms there, 150 ms back


def test_sigint_stops_cleanly_and_writes_the_summary(emulator, tmp_path):
    summary = tmp_path / "summary.json"
    emu = emulator(extra=("--summary", str(summary)))
    os.killpg(emu.proc.popen.pid, signal.SIGINT)
    assert emu.proc.popen.wait(10) == 0
    data = json.loads(summary.read_text())
    assert set(data) == {"sim_time_s", "unix_start_s", "collisions", "fish"} and data["fish"]["1"]["final_cell"] == [1, 1]


def test_a_signing_fish_signs_its_telemetry_and_refuses_unsigned_commands(emulator, ground, tmp_path):
    key = bytes(range(32))
    emu = emulator(scenario_file(tmp_path, """
        [[fish]]
        id = 1
        start = [1, 1]
        signing_key_env = "SHOAL_TEST_SIGNING_KEY"
    """), env={"SHOAL_TEST_SIGNING_KEY": key.hex()})
    signed, unsigned = ground(emu.port()), ground(emu.port())
    signed.conn.setup_signing(key, sign_outgoing=True)
    assert signed.recv("HEARTBEAT")._signed
    unsigned.recv("HEARTBEAT")
    unsigned.mav.command_long_send(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    assert signed.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION).result == 0
    for _ in range(3):  # 3 s of sim time after the unsigned ARM: it never took effect
        hb = unsigned.recv(["HEARTBEAT", "COMMAND_ACK"])
        assert hb.get_type() == "HEARTBEAT" and not hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert signed.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == mavlink.MAV_RESULT_ACCEPTED
