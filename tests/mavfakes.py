"""Fake MAVLink peers for the tests: the mission protocol's vehicle side, a TCP vehicle, a ground station.

`SimVehicle` is the vehicle side of the mission protocol reduced from
ArduPilot's ``MissionItemProtocol`` (legacy MISSION_REQUEST, INVALID_SEQUENCE
for an item it did not ask for, ERROR for an item after the upload,
re-requests on its own timer, item 0 overwritten with home, non-INT frame
numbers on download), without sockets. `FakeVehicle` is a small ArduSub
look-alike on a TCP server thread: HEARTBEAT, GLOBAL_POSITION_INT, ATTITUDE,
SYSTEM_TIME (its clock runs at ``speedup``), HOME_POSITION and
LOCAL_POSITION_NED only once its "EKF origin" is set, COMMAND_LONG answers
(AUTO refused with MAV_RESULT_FAILED before the origin), and the mission
protocol of `SimVehicle`; tests can silence it, drop its client, and make it
send garbage, foreign systems' messages and sonar. `Ground` is a pymavlink
ground station for the emulator.
"""

from __future__ import annotations

import math
import queue
import selectors
import socket
import threading
import time

from procs import free_port

from companion.grid import GridSpec
from companion.mavlink import MODE_AUTO, MODE_MANUAL, mavlink, mavutil
from companion.mavlink.mission import (
    Endpoints,
    MissionDownload,
    MissionItem,
    MissionUpload,
    waypoint_items,
)

VEHICLE = 1
GCS, GCS_COMP = 255, 191
HOME = (33.8103, -118.3939)
UNIX_START = 1_700_000_000.0
GRID10 = GridSpec(rows=10, cols=10, cell_m=1.0, origin_lat=33.8103, origin_lon=-118.3939)


def wire(msg, src_system=VEHICLE, src_component=1):
    """``msg`` as it arrives after encoding and decoding (headers set, floats in float32)."""
    sender = mavlink.MAVLink(None, srcSystem=src_system, srcComponent=src_component)
    return mavlink.MAVLink(None).decode(bytearray(msg.pack(sender)))



class SimVehicle:
    """The vehicle side of the mission protocol, sans-IO like the machines under test.

    ``rerequest_s``: how long it waits for an item before asking again (ArduPilot: 1 s;
    the mission protocol's recommended item timeout: 0.25 s). ``upload_timeout_s``: silence after which it
    cancels an upload (ArduPilot: 8 s).
    """

    def __init__(self, *, rerequest_s=1.0, upload_timeout_s=8.0, legacy=True, sysid=VEHICLE, home=HOME):
        self.rerequest_s = rerequest_s
        self.upload_timeout_s = upload_timeout_s
        self.legacy = legacy
        self.sysid = sysid
        self.home = MissionItem(frame=0, command=16, x=round(home[0] * 1e7), y=round(home[1] * 1e7), z=0.0)
        self.mission: list[MissionItem] = [self.home]
        self.receiving = False
        self.uploads_completed = 0
        self._incoming: list[MissionItem] = []
        self._count = 0
        self._last_receive = self._last_request = 0.0

    def on_message(self, msg, now):
        kind = msg.get_type()
        if kind == "MISSION_COUNT":
            return self._on_count(msg.count, now)
        if kind == "MISSION_ITEM_INT":
            return self._on_item(msg, now)
        if kind == "MISSION_REQUEST_LIST":
            if self.receiving:
                return [self._ack(mavlink.MAV_MISSION_DENIED)]
            return [mavlink.MAVLink_mission_count_message(GCS, GCS_COMP, len(self.mission), 0)]
        if kind == "MISSION_REQUEST_INT":
            return self._on_download_request(msg.seq)
        return []

    def poll(self, now):
        if not self.receiving:
            return []
        if now - self._last_receive > self.upload_timeout_s:
            self.receiving = False
            return [self._ack(mavlink.MAV_MISSION_OPERATION_CANCELLED)]
        if now - self._last_request > self.rerequest_s:
            return [self._request(now)]
        return []

    def _on_count(self, count, now):
        self.receiving, self._count, self._incoming = True, count, []
        self._last_receive = now
        if count == 0:
            return self._complete()
        return [self._request(now)]

    def _on_item(self, msg, now):
        if not self.receiving:
            return [self._ack(mavlink.MAV_MISSION_ERROR)]
        if msg.seq != len(self._incoming):
            return [self._ack(mavlink.MAV_MISSION_INVALID_SEQUENCE)]
        self._incoming.append(MissionItem.from_msg(msg))
        self._last_receive = now
        if len(self._incoming) == self._count:
            return self._complete()
        return [self._request(now)]

    def _complete(self):
        self.receiving = False
        self.mission = [self.home] + self._incoming[1:]
        self.uploads_completed += 1
        return [self._ack(mavlink.MAV_MISSION_ACCEPTED)]

    def _on_download_request(self, seq):
        if self.receiving:
            return [self._ack(mavlink.MAV_MISSION_DENIED)]
        if seq >= len(self.mission):
            return [self._ack(mavlink.MAV_MISSION_INVALID_SEQUENCE)]
        item = self.mission[seq]
        frame = {6: 3, 5: 0, 11: 10}.get(item.frame, item.frame)  # ArduPilot reports non-INT frames
        return [MissionItem(**{**vars(item), "frame": frame}).to_msg(GCS, GCS_COMP, seq)]

    def _request(self, now):
        self._last_request = now
        cls = mavlink.MAVLink_mission_request_message if self.legacy else mavlink.MAVLink_mission_request_int_message
        return cls(GCS, GCS_COMP, len(self._incoming), 0)

    def _ack(self, result):
        return mavlink.MAVLink_mission_ack_message(GCS, GCS_COMP, result, 0)


def until(predicate, timeout_s=5.0, what="condition"):
    """Poll ``predicate`` until true or raise after ``timeout_s`` (a deadline, not a sleep)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.01)
    raise AssertionError(f"{what} not true within {timeout_s} s")


def _setup_signing(mav, key: bytes) -> None:
    """MAVLink 2 signing on a bare pymavlink encoder/parser, as ``mavfile.setup_signing`` does it."""
    mav.signing.secret_key = key
    mav.signing.sign_outgoing = True
    mav.signing.link_id = 0
    mav.signing.timestamp = int((time.time() - 1420070400) * 1e5)  # 10 us units since 2015-01-01


class _Out:
    """File-like sink for a pymavlink encoder: writes to the current client socket, if any."""

    def __init__(self, vehicle):
        self.vehicle = vehicle

    def write(self, data: bytes) -> None:
        sock = self.vehicle.client
        if sock is not None and not self.vehicle.silent.is_set():
            try:
                sock.sendall(data)
            except OSError:
                pass


class FakeVehicle:
    """A one-client MAVLink TCP server on an ephemeral port, run by its own thread."""

    TELEMETRY_HZ = 20.0

    def __init__(
        self, sysid=1, *, origin_after_s: float | None = 0.0, speedup=1.0, drop_commands=None, signing_key=None,
        set_current_command=False,
    ):
        self.sysid = sysid
        self.speedup = speedup
        self.origin_after_s = origin_after_s
        self.drop_commands = dict(drop_commands or {})  # command id -> how many to ignore
        self.listener = socket.create_server(("127.0.0.1", free_port()))
        self.port = self.listener.getsockname()[1]
        self.client: socket.socket | None = None
        self.silent = threading.Event()
        self.enc = mavlink.MAVLink(_Out(self), srcSystem=sysid, srcComponent=1)
        self.parser = mavlink.MAVLink(None)
        self.parser.robust_parsing = True
        if signing_key is not None:  # sign what it sends, refuse what is unsigned or signed otherwise
            for mav in (self.enc, self.parser):
                _setup_signing(mav, signing_key)
        self.mission = SimVehicle(sysid=sysid, rerequest_s=0.25)
        self.received: list = []  # every message from the companion
        self.intervals: dict[int, float] = {}
        self.armed, self.custom_mode, self.mission_current = False, MODE_MANUAL, 0
        self.accepts = 0
        self.set_current_command = set_current_command  # MAV_CMD_DO_SET_MISSION_CURRENT, else unsupported
        self._actions: queue.Queue = queue.Queue()
        self._sel = selectors.DefaultSelector()
        self._stop = threading.Event()
        self._t0 = time.monotonic()
        self._next_telemetry = 0.0
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    # -- test controls (run on the server thread) ---------------------------

    @property
    def connection(self) -> str:
        return f"tcp:127.0.0.1:{self.port}"

    def do(self, fn) -> None:
        self._actions.put(fn)

    def drop_client(self) -> None:
        self.do(self._drop)

    def send_garbage(self, data: bytes = b"\xfd\x09garbage-not-mavlink\xfe\x00\x01" * 3) -> None:
        self.do(lambda: _Out(self).write(data))

    def send_foreign_heartbeat(self, sysid=99) -> None:
        enc = mavlink.MAVLink(_Out(self), srcSystem=sysid, srcComponent=1)
        self.do(lambda: enc.heartbeat_send(mavlink.MAV_TYPE_SUBMARINE, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 99, 4))

    def send_obstacle(self, distances) -> None:
        cm = list(distances) + [65535] * (72 - len(distances))
        self.do(lambda: self.enc.obstacle_distance_send(123, 0, cm, 0, 20, 1000, 5.0, -10.0, mavlink.MAV_FRAME_BODY_FRD))

    def received_of(self, kind: str) -> list:
        return [m for m in list(self.received) if m.get_type() == kind]

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        if self.client is not None:
            self.client.close()
        self.listener.close()

    # -- the server thread ------------------------------------------------------

    def elapsed(self) -> float:
        return time.monotonic() - self._t0

    def origin_ready(self) -> bool:
        return self.origin_after_s is not None and self.elapsed() >= self.origin_after_s

    def _run(self) -> None:
        self._sel.register(self.listener, selectors.EVENT_READ)
        while not self._stop.is_set():
            for key, _ in self._sel.select(0.01):
                if key.fileobj is self.listener:
                    self._accept()
                else:
                    self._read(key.fileobj)
            while not self._actions.empty():
                self._actions.get()()
            self._periodic()
        self._sel.close()

    def _accept(self) -> None:
        sock, _ = self.listener.accept()
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._drop()
        self.client = sock
        self._sel.register(sock, selectors.EVENT_READ)

    def _drop(self) -> None:
        if self.client is not None:
            self._sel.unregister(self.client)
            self.client.close()
            self.client = None

    def _read(self, sock) -> None:
        try:
            data = sock.recv(65536)
        except OSError:
            data = b""
        if not data:
            self._drop()
            return
        if self.silent.is_set():
            return
        for msg in self.parser.parse_buffer(data) or []:
            if msg.get_type() != "BAD_DATA":
                self.received.append(msg)
                self._handle(msg)

    def _handle(self, msg) -> None:
        kind = msg.get_type()
        if kind == "COMMAND_LONG":
            self._command(msg)
        elif kind == "MISSION_SET_CURRENT":
            self.mission_current = msg.seq
            self.enc.mission_current_send(msg.seq)
        else:
            for reply in self.mission.on_message(msg, time.monotonic()):
                self.enc.send(reply)

    def _command(self, msg) -> None:
        if self.drop_commands.get(msg.command, 0) > 0:
            self.drop_commands[msg.command] -= 1
            return
        result = self._command_result(msg)
        self.enc.command_ack_send(msg.command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())

    def _command_result(self, msg) -> int:
        c, ok, failed = msg.command, mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_FAILED
        if c == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            self.intervals[int(msg.param1)] = msg.param2
            return ok
        if c == mavlink.MAV_CMD_REQUEST_MESSAGE and int(msg.param1) == mavlink.MAVLINK_MSG_ID_HOME_POSITION:
            if not self.origin_ready():
                return failed
            self.enc.home_position_send(round(HOME[0] * 1e7), round(HOME[1] * 1e7), 0, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0)
            return ok
        if c == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            self.armed = msg.param1 == 1
            return ok
        if c == mavlink.MAV_CMD_DO_SET_MODE:
            if int(msg.param2) == MODE_AUTO and not self.origin_ready():
                return failed
            self.custom_mode = int(msg.param2)
            return ok
        if c == mavlink.MAV_CMD_DO_SET_MISSION_CURRENT and self.set_current_command:
            self.enc.mission_current_send(self.mission_current)  # the stream's last report, sent just before
            self.mission_current = int(msg.param1)
            return ok
        if c == mavlink.MAV_CMD_MISSION_START:
            return ok if self.armed and self.custom_mode == MODE_AUTO else failed
        return mavlink.MAV_RESULT_UNSUPPORTED

    def _periodic(self) -> None:
        now = time.monotonic()
        for reply in self.mission.poll(now):
            self.enc.send(reply)
        if now < self._next_telemetry or self.client is None:
            return
        self._next_telemetry = now + 1.0 / self.TELEMETRY_HZ
        t = self.elapsed()
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
        self.enc.heartbeat_send(mavlink.MAV_TYPE_SUBMARINE, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, base, self.custom_mode, 4)
        north = 0.5 * t  # swims north at 0.5 m/s, 2 m deep
        lat = HOME[0] + math.degrees(north / 6_378_137.0)
        self.enc.global_position_int_send(int(t * 1000), round(lat * 1e7), round(HOME[1] * 1e7), -2000, -2000, 50, 0, 0, 9000)
        self.enc.attitude_send(int(t * 1000), 0, 0, math.radians(10.0), 0, 0, 0)
        self.enc.system_time_send(int((UNIX_START + self.speedup * t) * 1e6), int(t * 1000))
        if self.origin_ready():
            self.enc.local_position_ned_send(int(t * 1000), north, 0.0, 2.0, 0.5, 0, 0)


class Ground:
    """A pymavlink ground station; `drive` runs a mission transfer state machine over it."""

    def __init__(self, port: int):
        self.conn = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=255, source_component=190)

    def recv(self, kind: str, timeout_s: float = 10.0, cond=None):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            msg = self.conn.recv_match(type=kind, blocking=True, timeout=max(0.01, deadline - time.monotonic()))
            if msg is not None and msg.get_srcSystem() == 1 and (cond is None or cond(msg)):
                return msg
        raise AssertionError(f"no {kind} within {timeout_s} s")

    def drive(self, transfer, timeout_s: float = 20.0):
        for msg in transfer.start(time.monotonic()):
            self.conn.mav.send(msg)
        deadline = time.monotonic() + timeout_s
        while not transfer.done and time.monotonic() < deadline:
            msg = self.conn.recv_match(blocking=True, timeout=0.02)
            now = time.monotonic()
            for m in (transfer.on_message(msg, now) if msg is not None else []) + transfer.poll(now):
                self.conn.mav.send(m)
        assert transfer.ok, f"transfer failed: {transfer.error}"
        return transfer

    def upload(self, items):
        return self.drive(MissionUpload(items, Endpoints(1, own_component=190)))

    def download(self):
        return self.drive(MissionDownload(Endpoints(1, own_component=190))).items


def grid10_mission(cells, depth_m: float = 2.0):
    return waypoint_items([GRID10.cell_latlon(c) for c in cells], GRID10.cell_latlon((0, 0)), depth_m)
