"""One MAVLink link to one vehicle: a reader thread, a state snapshot, blocking operations.

`VehicleLink` opens any pymavlink connection string (``tcp:``, ``udpin:``,
``udpout:``, a serial device), and runs one reader thread that

* receives every message (``select`` then ``recv_msg`` until empty), drops and
  counts garbage (pymavlink ``BAD_DATA``) and messages from other system ids;
  refuses (and counts as ``bad_values``) positions off the globe and NaN
  attitudes or local positions, so the state keeps the last good values;
* keeps a `VehicleState` snapshot: heartbeat, global and local position,
  heading, home, mission progress, the fleet clock (SYSTEM_TIME);
* sends the companion's own HEARTBEAT at 1 Hz (MAV_TYPE_ONBOARD_CONTROLLER,
  MAV_AUTOPILOT_INVALID, component 191);
* asks for message rates (SET_MESSAGE_INTERVAL) and HOME_POSITION
  (MAV_CMD_REQUEST_MESSAGE) when the vehicle is first heard and again when the
  link comes back after `LINK_LOST_S` of silence;
* puts `LinkEvent` ("connected", "lost", "back") on ``events`` and every
  OBSTACLE_DISTANCE, with the pose at that moment, on ``obstacles``;
* routes mission-protocol messages and COMMAND_ACKs to the operation waiting
  for them.

The blocking operations (`wait_heartbeat`, `upload_mission`, `command_long`,
`set_mode_until_accepted`, ...) are called from the daemon's own per-fish
thread; one mission transfer and one command run at a time per link. All
access to the pymavlink connection (receive and send) is serialised by one
lock, because pymavlink's encoder and sockets are not thread-safe.
"""

from __future__ import annotations

import collections
import logging
import math
import queue
import select
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

from companion.mavlink import (
    AUTOPILOT_COMPONENT,
    COMPANION_COMPONENT,
    mavlink,
    mavutil,
)
from companion.mavlink.mission import (
    GCS_SYSTEM,
    Endpoints,
    MissionDownload,
    MissionDownloadError,
    MissionItem,
    MissionUpload,
    MissionUploadError,
    UploadResult,
)

log = logging.getLogger(__name__)

__all__ = [
    "VehicleLink", "VehicleState", "Heartbeat", "GlobalPosition", "LocalPosition", "Home",
    "ObstacleReading", "LinkEvent", "FleetClock", "LinkError", "CommandRejected",
    "CommandTimeout", "MissionUploadError", "MissionDownloadError", "UploadResult",
]  # fmt: skip

LINK_LOST_S = 3.0
"""Silence after which the link counts as lost."""
HEARTBEAT_PERIOD_S = 1.0
"""Period of the companion's own HEARTBEAT."""
POSITION_STALE_S = 2.0
"""A position older than this does not make the position valid."""
RECV_POLL_S = 0.05
"""Longest the reader waits for input before it runs its periodic tasks."""
RECONNECT_BACKOFF_S = 0.5
"""Pause between reconnection attempts after a connection error."""
HOME_RETRY_S = 2.0
"""HOME_POSITION is asked for again this often until it arrives (ArduSub has none before the EKF origin)."""
RATE_RETRY_S = 2.0
"""SET_MESSAGE_INTERVAL requests are repeated this often until every stream has been seen ..."""
RATE_ATTEMPTS = 5
"""... at most this many times per (re)connection."""
COMMAND_TIMEOUT_S = 1.0
"""Wait for a COMMAND_ACK before resending the COMMAND_LONG."""
COMMAND_RETRIES = 5
"""COMMAND_LONG resends (with rising ``confirmation``) before giving up; the mission protocol's 5.

Six attempts still fail 0.51**6 ~ 2 % of the time on a link losing 30 % each
way; callers that must get through such a link pass more."""
MODE_RETRY_S = 1.0
"""Pause between attempts of `VehicleLink.set_mode_until_accepted`."""
TRANSFER_POLL_S = 0.02
"""Tick of a mission transfer's timers while no message arrives."""
OBSTACLE_QUEUE_SIZE = 256
"""Readings kept for a slow consumer; older ones are dropped (and counted)."""
MAX_DRAIN = 500
"""Messages handled per reader turn, so that periodic tasks are never starved."""

STREAM_RATES_HZ = {
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 10.0,  # sonar returns are projected from the latest pose:
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 4.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: 10.0,  # keep it within 0.1 s of the ping
    mavlink.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0,
}
"""Rates asked for with SET_MESSAGE_INTERVAL at connect (message id -> Hz)."""
_CONFIRMING_STREAMS = frozenset({"GLOBAL_POSITION_INT", "ATTITUDE", "SYSTEM_TIME"})
# LOCAL_POSITION_NED is absent until ArduSub's EKF has an origin, so it cannot confirm the request.

_MISSION_MESSAGES = frozenset(
    {"MISSION_REQUEST", "MISSION_REQUEST_INT", "MISSION_ACK", "MISSION_COUNT", "MISSION_ITEM", "MISSION_ITEM_INT"}
)
_NOT_AUTOPILOTS = frozenset(
    {mavlink.MAV_TYPE_GCS, mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_TYPE_GIMBAL, mavlink.MAV_TYPE_CAMERA}
)


class LinkError(Exception):
    """A link that cannot be opened, is closed, or a vehicle that did not answer in time."""


class CommandTimeout(LinkError):
    """No COMMAND_ACK for a command after all its retries."""


class CommandRejected(LinkError):
    """A COMMAND_ACK with a result other than MAV_RESULT_ACCEPTED; ``result`` holds it."""

    def __init__(self, fish: str, what: str, result: int):
        super().__init__(f"{fish}: {what} rejected with {mav_result_name(result)}")
        self.fish = fish
        self.what = what
        self.result = result


def _on_globe(lat_e7: int, lon_e7: int) -> bool:
    """Whether a latitude/longitude in 1e-7 degrees can exist.

    >>> _on_globe(338103000, -1183939000), _on_globe(910000000, 0)
    (True, False)
    """
    return -900_000_000 <= lat_e7 <= 900_000_000 and -1_800_000_000 <= lon_e7 <= 1_800_000_000


def mav_result_name(code: int) -> str:
    """The MAV_RESULT name of a COMMAND_ACK result.

    >>> mav_result_name(0), mav_result_name(4)
    ('MAV_RESULT_ACCEPTED', 'MAV_RESULT_FAILED')
    """
    entry = mavlink.enums["MAV_RESULT"].get(code)
    return entry.name if entry is not None else f"MAV_RESULT_{code}"


def command_name(command: int) -> str:
    """The MAV_CMD name of a command id.

    >>> command_name(400)
    'MAV_CMD_COMPONENT_ARM_DISARM'
    """
    entry = mavlink.enums["MAV_CMD"].get(command)
    return entry.name if entry is not None else f"MAV_CMD_{command}"


# --------------------------------------------------------------------------
# Value types
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class Heartbeat:
    """The vehicle's last HEARTBEAT; ``time_s`` is local monotonic time of receipt."""

    time_s: float
    armed: bool
    base_mode: int
    custom_mode: int
    system_status: int
    mav_type: int


@dataclass(frozen=True)
class GlobalPosition:
    """GLOBAL_POSITION_INT in SI units; ``depth_m`` is positive below home (ArduSub's surface)."""

    time_s: float
    lat: float
    lon: float
    depth_m: float
    alt_msl_m: float
    heading_deg: float | None
    vn_mps: float
    ve_mps: float
    vd_mps: float

    @classmethod
    def from_msg(cls, msg, time_s: float) -> GlobalPosition:
        return cls(
            time_s=time_s,
            lat=msg.lat / 1e7,
            lon=msg.lon / 1e7,
            depth_m=-msg.relative_alt / 1000.0,
            alt_msl_m=msg.alt / 1000.0,
            heading_deg=None if msg.hdg == 65535 else msg.hdg / 100.0,
            vn_mps=msg.vx / 100.0,
            ve_mps=msg.vy / 100.0,
            vd_mps=msg.vz / 100.0,
        )


@dataclass(frozen=True)
class LocalPosition:
    """LOCAL_POSITION_NED: metres from the EKF origin, north/east/down."""

    time_s: float
    north_m: float
    east_m: float
    down_m: float


@dataclass(frozen=True)
class Home:
    """HOME_POSITION: latitude/longitude in degrees, altitude above mean sea level in metres."""

    time_s: float
    lat: float
    lon: float
    alt_msl_m: float


class FleetClock:
    """The vehicle's UNIX time (SYSTEM_TIME) extrapolated on the local monotonic clock.

    The emulator's clock runs at ``--speedup`` times the wall clock, so a plain
    offset would be wrong by (speedup - 1) seconds per second since the last
    sample. The rate is estimated over the samples of the last `WINDOW_S`
    seconds (oldest to newest, so receive jitter averages out); it is 1 until
    the samples span `MIN_SPAN_S`. A clock that runs backwards restarts the estimate.

    >>> c = FleetClock()
    >>> c.now(5.0) is None
    True
    >>> for m in range(4):
    ...     c.update(unix_s=1000.0 + 10 * m, mono_s=float(m))
    >>> c.rate, c.now(3.5)
    (10.0, 1035.0)
    """

    WINDOW_S = 30.0
    MIN_SPAN_S = 0.5  # four SYSTEM_TIME samples at a speedup of 8 (1 Hz on the vehicle's clock)

    def __init__(self) -> None:
        self._samples: collections.deque[tuple[float, float]] = collections.deque(maxlen=1000)
        self.rate = 1.0

    def update(self, unix_s: float, mono_s: float) -> None:
        """Add one SYSTEM_TIME sample: the vehicle's UNIX time and the local monotonic time of receipt."""
        if self._samples and unix_s < self._samples[-1][0]:
            log.info("vehicle clock went back by %.3f s; restarting the fleet clock", self._samples[-1][0] - unix_s)
            self._samples.clear()
            self.rate = 1.0
        self._samples.append((unix_s, mono_s))
        while mono_s - self._samples[0][1] > self.WINDOW_S:
            self._samples.popleft()
        (u0, m0), (u1, m1) = self._samples[0], self._samples[-1]
        if m1 - m0 >= self.MIN_SPAN_S:
            self.rate = (u1 - u0) / (m1 - m0)

    def now(self, mono_s: float) -> float | None:
        """Fleet time (UNIX seconds on the vehicle's clock) at local monotonic ``mono_s``; None before any sample."""
        if not self._samples:
            return None
        u1, m1 = self._samples[-1]
        return u1 + self.rate * (mono_s - m1)


@dataclass(frozen=True)
class VehicleState:
    """A snapshot of what the link knows about its vehicle; times are local monotonic seconds."""

    sysid: int
    heartbeat: Heartbeat | None = None
    position: GlobalPosition | None = None
    local: LocalPosition | None = None
    heading_deg: float | None = None
    yaw_rate_dps: float = 0.0  # from ATTITUDE.yawspeed; vehicle-clock degrees per second
    heading_time_s: float | None = None  # local monotonic time of the last ATTITUDE
    home: Home | None = None
    mission_current: int | None = None
    last_reached: int | None = None
    last_heard: float | None = None

    @property
    def armed(self) -> bool:
        return self.heartbeat is not None and self.heartbeat.armed

    @property
    def custom_mode(self) -> int | None:
        return None if self.heartbeat is None else self.heartbeat.custom_mode

    def position_valid_at(self, now: float) -> bool:
        """Whether the position can be trusted: home known and a position newer than `POSITION_STALE_S`.

        ArduSub sends no HOME_POSITION until its EKF has an origin (about 40 s in
        SITL), so home is the gate; a fresh GLOBAL_POSITION_INT (or, failing
        that, LOCAL_POSITION_NED) shows positions are still arriving.
        """
        if self.home is None:
            return False
        times = [p.time_s for p in (self.position, self.local) if p is not None]
        return bool(times) and now - max(times) <= POSITION_STALE_S


@dataclass(frozen=True)
class ObstacleReading:
    """One OBSTACLE_DISTANCE with the pose the vehicle had when it arrived.

    ``distances_cm`` as sent: ``max_distance_cm + 1`` is "nothing seen",
    65535 an unused sector. Sector i points ``angle_offset_deg + i * increment_deg``
    from the vehicle's heading (MAV_FRAME_BODY_FRD).
    """

    time_s: float
    fleet_time_s: float | None
    time_usec: int
    frame: int
    distances_cm: tuple[int, ...]
    increment_deg: float
    angle_offset_deg: float
    min_distance_cm: int
    max_distance_cm: int
    position: GlobalPosition | None
    local: LocalPosition | None
    heading_deg: float | None
    yaw_rate_dps: float = 0.0
    heading_time_s: float | None = None

    @classmethod
    def from_msg(cls, msg, state: VehicleState, time_s: float, fleet_time_s: float | None) -> ObstacleReading:
        return cls(
            time_s=time_s,
            fleet_time_s=fleet_time_s,
            time_usec=msg.time_usec,
            frame=msg.frame,
            distances_cm=tuple(msg.distances),
            increment_deg=msg.increment_f if msg.increment_f > 0 else float(msg.increment),
            angle_offset_deg=msg.angle_offset,
            min_distance_cm=msg.min_distance,
            max_distance_cm=msg.max_distance,
            position=state.position,
            local=state.local,
            heading_deg=state.heading_deg,
            yaw_rate_dps=state.yaw_rate_dps,
            heading_time_s=state.heading_time_s,
        )


@dataclass(frozen=True)
class LinkEvent:
    """A change of the link: ``kind`` is "connected" (first heartbeat), "lost" or "back"."""

    kind: str
    time_s: float


@dataclass
class LinkCounters:
    """Counts for the monitor; written by the reader thread only."""

    received: int = 0
    bad_data: int = 0
    foreign_system: int = 0
    bad_values: int = 0  # messages from the vehicle refused for NaN or impossible values (position off the globe)
    obstacles_dropped: int = 0
    io_errors: int = 0
    handler_errors: int = 0
    reconnects: int = 0
    sent: int = 0
    heartbeats_sent: int = 0
    lost: int = 0


@dataclass
class _Requests:
    """What the reader still has to ask the vehicle for after a (re)connection."""

    rates_attempts: int = RATE_ATTEMPTS  # nothing to do until the vehicle is heard
    rates_next_s: float = 0.0
    streams_seen: set[str] = field(default_factory=set)
    home_wanted: bool = False
    home_next_s: float = 0.0

    def reset(self, now: float) -> None:
        self.rates_attempts, self.rates_next_s = 0, now
        self.streams_seen = set()
        self.home_wanted, self.home_next_s = True, now


# --------------------------------------------------------------------------
# The link
# --------------------------------------------------------------------------


class VehicleLink:
    """The companion's MAVLink link to one vehicle.

    Parameters
    ----------
    connection
        A pymavlink connection string: ``tcp:127.0.0.1:5760``, ``udpin:0.0.0.0:14550``,
        ``udpout:10.0.0.2:14550``, ``/dev/ttyACM0`` (``baud`` applies), ...
    sysid
        The vehicle's system id (the fish id); messages from other systems are ignored and counted.
    name
        How errors and logs name this vehicle (default ``"fish <sysid>"``).
    source_system, source_component
        The companion's own ids (default 255 and MAV_COMP_ID_ONBOARD_COMPUTER, 191).
    signing_key
        A 32-byte MAVLink 2 signing key, or None for no signing.
    connect_retries
        Connection attempts when opening (pymavlink's ``retries``); reconnections try once per turn.

    Raises
    ------
    LinkError
        If the connection cannot be opened.
    ValueError
        If ``signing_key`` is not 32 bytes.
    """

    def __init__(
        self,
        connection: str,
        sysid: int,
        *,
        name: str | None = None,
        source_system: int = GCS_SYSTEM,
        source_component: int = COMPANION_COMPONENT,
        signing_key: bytes | None = None,
        baud: int = 115200,
        connect_retries: int = 3,
    ) -> None:
        self.connection = connection
        self.sysid = sysid
        self.name = name or f"fish {sysid}"
        self.endpoints = Endpoints(sysid, AUTOPILOT_COMPONENT, source_system, source_component)
        self.events: queue.Queue[LinkEvent] = queue.Queue()
        self.obstacles: queue.Queue[ObstacleReading] = queue.Queue(maxsize=OBSTACLE_QUEUE_SIZE)
        self.counters = LinkCounters()
        self.clock = FleetClock()
        self._state = VehicleState(sysid=sysid)
        self._changed = threading.Condition()
        self._io_lock = threading.Lock()
        self._mission_lock = threading.Lock()
        self._command_lock = threading.Lock()
        self._mission_inbox: queue.Queue | None = None
        self._ack_inbox: tuple[int, queue.Queue] | None = None
        self._requests = _Requests()
        self._lost = False
        self._next_heartbeat_s = 0.0
        self._closing = threading.Event()
        self._socket = None  # the TCP socket last seen, to notice pymavlink's reconnections
        self._conn = self._open(baud, connect_retries, signing_key)
        self._handlers = self._message_handlers()
        self._thread = threading.Thread(target=self._run, name=f"mavlink-{self.name}", daemon=True)
        self._thread.start()

    # -- public: state ------------------------------------------------------

    @property
    def state(self) -> VehicleState:
        """The latest snapshot (replaced, never mutated, by the reader thread)."""
        return self._state

    @property
    def position_valid(self) -> bool:
        return self._state.position_valid_at(time.monotonic())

    @property
    def lost(self) -> bool:
        """Whether the vehicle has been silent for more than `LINK_LOST_S` (False before it is first heard)."""
        return self._lost

    def fleet_time(self) -> float | None:
        """The fleet clock now: the vehicle's UNIX time (SYSTEM_TIME), None before the first SYSTEM_TIME."""
        return self.clock.now(time.monotonic())

    def stats(self) -> dict[str, int]:
        """The counters, for the monitor."""
        return dict(vars(self.counters))

    # -- public: waiting ----------------------------------------------------

    def wait_heartbeat(self, timeout_s: float) -> Heartbeat:
        """Block until the vehicle's HEARTBEAT has been received (at any time); return it.

        Raises
        ------
        LinkError
            If none arrives within ``timeout_s``.
        """
        if not self._wait_until(lambda s: s.heartbeat is not None, timeout_s):
            raise LinkError(f"{self.name}: no HEARTBEAT from system {self.sysid} on {self.connection} within {timeout_s} s")
        return self._state.heartbeat

    def wait_position(self, timeout_s: float) -> VehicleState:
        """Block until the position is valid (home known, positions arriving); return the state.

        Raises
        ------
        LinkError
            If it is not valid within ``timeout_s``; the message says what is missing.
        """
        if not self._wait_until(lambda s: s.position_valid_at(time.monotonic()), timeout_s):
            s = self._state
            missing = "HOME_POSITION" if s.home is None else "a fresh position"
            raise LinkError(f"{self.name}: position not valid within {timeout_s} s (no {missing})")
        return self._state

    # -- public: missions ---------------------------------------------------

    def upload_mission(self, items: Sequence[MissionItem], timeout_s: float = 30.0) -> UploadResult:
        """Upload a whole mission (seq 0 first) with `MissionUpload`; block until it ends.

        Returns the outcome rather than raising for a refused or timed-out upload
        (``UploadResult.ok``, ``error``); `check_upload` turns it into an exception.

        Raises
        ------
        LinkError
            If the link is closed.
        """
        machine = MissionUpload(items, self.endpoints)
        start = time.monotonic()
        self._run_transfer(machine, timeout_s)
        error = machine.error if machine.done else "timeout"
        result = UploadResult(
            ok=machine.ok, error=None if machine.ok else error, elapsed_s=time.monotonic() - start,
            retries=machine.resends, verified=machine.verified,
        )  # fmt: skip
        log.info("%s: upload of %d items %s in %.3f s (%d resends)", self.name, len(items),
                 "accepted" if result.ok else f"failed ({result.error})", result.elapsed_s, result.retries)  # fmt: skip
        return result

    def check_upload(self, result: UploadResult) -> UploadResult:
        """``result`` if it is ok; otherwise raise `MissionUploadError` naming the fish and the error."""
        if not result.ok:
            raise MissionUploadError(f"{self.name}: mission upload failed: {result.error} after {result.elapsed_s:.2f} s")
        return result

    def download_mission(self, timeout_s: float = 30.0) -> list[MissionItem]:
        """Download the vehicle's mission with `MissionDownload`.

        Raises
        ------
        MissionDownloadError
            If the vehicle refuses or does not answer in time.
        """
        machine = MissionDownload(self.endpoints)
        self._run_transfer(machine, timeout_s)
        if not machine.ok:
            error = machine.error if machine.done else "timeout"
            raise MissionDownloadError(f"{self.name}: mission download failed: {error}")
        return machine.items

    # -- public: commands ---------------------------------------------------

    def command_long(
        self, command: int, params: Sequence[float] = (), *, retries: int = COMMAND_RETRIES,
        timeout_s: float = COMMAND_TIMEOUT_S,
    ) -> int:  # fmt: skip
        """Send COMMAND_LONG (resending with rising ``confirmation``) and return the COMMAND_ACK result.

        MAV_RESULT_IN_PROGRESS extends the wait for the final result.

        Raises
        ------
        CommandTimeout
            If no COMMAND_ACK arrives after ``retries`` resends.
        """
        p = [float(v) for v in params] + [0.0] * (7 - len(params))
        inbox: queue.Queue = queue.Queue()
        with self._command_lock:
            self._ack_inbox = (command, inbox)
            try:
                for confirmation in range(retries + 1):
                    self._send(self._command_msg(command, confirmation, p))
                    result = self._await_ack(inbox, timeout_s)
                    if result is not None:
                        return result
            finally:
                self._ack_inbox = None
        raise CommandTimeout(
            f"{self.name}: no COMMAND_ACK for {command_name(command)} after {retries + 1} attempts of {timeout_s} s"
        )

    def arm(self, arm: bool = True) -> None:
        """Arm (or disarm) the vehicle; raise `CommandRejected` unless accepted."""
        what = "arm" if arm else "disarm"
        self._accepted(what, self.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, [1.0 if arm else 0.0]))

    def set_mode(self, custom_mode: int) -> None:
        """MAV_CMD_DO_SET_MODE with MAV_MODE_FLAG_CUSTOM_MODE_ENABLED; raise `CommandRejected` unless accepted."""
        result = self.command_long(
            mavlink.MAV_CMD_DO_SET_MODE, [mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, custom_mode]
        )
        self._accepted(f"mode {custom_mode}", result)

    def set_mode_until_accepted(self, custom_mode: int, timeout_s: float) -> int:
        """Ask for a mode every `MODE_RETRY_S` while the vehicle answers FAILED or TEMPORARILY_REJECTED.

        ArduSub refuses AUTO with MAV_RESULT_FAILED until its position estimate is
        ready. Returns the number of attempts made.

        Raises
        ------
        CommandRejected
            With the last refusal, if still refused after ``timeout_s``; at once for
            a permanent refusal (DENIED, UNSUPPORTED).
        CommandTimeout
            If the vehicle never answered.
        """
        deadline = time.monotonic() + timeout_s
        attempts = 0
        while True:
            attempts += 1
            try:
                self.set_mode(custom_mode)
                return attempts
            except CommandRejected as exc:
                if exc.result not in (mavlink.MAV_RESULT_FAILED, mavlink.MAV_RESULT_TEMPORARILY_REJECTED):
                    raise
                if time.monotonic() + MODE_RETRY_S > deadline:
                    raise
            except CommandTimeout:
                if time.monotonic() + MODE_RETRY_S > deadline:
                    raise
            if self._closing.wait(MODE_RETRY_S):
                raise LinkError(f"{self.name}: link closed while setting mode {custom_mode}")

    def start_mission(self) -> None:
        """MAV_CMD_MISSION_START from the first item; raise `CommandRejected` unless accepted."""
        self._accepted("mission start", self.command_long(mavlink.MAV_CMD_MISSION_START, [0, 0]))

    def set_current(self, seq: int, timeout_s: float = 2.0) -> None:
        """Make ``seq`` the current mission item.

        Uses MAV_CMD_DO_SET_MISSION_CURRENT; a vehicle that does not support it
        gets the legacy MISSION_SET_CURRENT, confirmed by MISSION_CURRENT.
        """
        result = self.command_long(mavlink.MAV_CMD_DO_SET_MISSION_CURRENT, [seq])
        if result != mavlink.MAV_RESULT_UNSUPPORTED:
            self._accepted(f"set current item {seq}", result)
            return
        self._send(mavlink.MAVLink_mission_set_current_message(self.sysid, AUTOPILOT_COMPONENT, seq))
        if not self._wait_until(lambda s: s.mission_current == seq, timeout_s):
            raise LinkError(f"{self.name}: MISSION_CURRENT did not become {seq} within {timeout_s} s")

    def close(self) -> None:
        """Stop the reader thread and close the connection (idempotent).

        Also safe when the vehicle went away first: pymavlink's TCP connection
        then holds no socket (``port`` None) and its own ``close`` would raise.
        """
        if self._closing.is_set():
            return
        self._closing.set()
        self._thread.join(timeout=5.0)
        with self._io_lock:
            if isinstance(self._conn, mavutil.mavtcp) and self._conn.port is None:
                log.debug("%s: closed (the vehicle had already dropped the connection)", self.name)
            else:
                try:
                    self._conn.close()
                except OSError as exc:
                    log.debug("%s: closing %s: %s", self.name, self.connection, exc)
        with self._changed:
            self._changed.notify_all()

    def __enter__(self) -> VehicleLink:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- opening ------------------------------------------------------------

    def _open(self, baud: int, retries: int, signing_key: bytes | None):
        ep = self.endpoints
        try:
            conn = mavutil.mavlink_connection(
                self.connection, baud=baud, source_system=ep.own_system, source_component=ep.own_component,
                autoreconnect=True, retries=retries, reconnect_delay=RECONNECT_BACKOFF_S,
            )  # fmt: skip
        except (OSError, ValueError) as exc:
            raise LinkError(f"{self.name}: cannot open {self.connection}: {exc}") from exc
        if hasattr(conn, "retries"):
            conn.retries = 0  # reconnect once per reader turn; the reader paces the attempts
        if signing_key is not None:
            if len(signing_key) != 32:
                conn.close()
                raise ValueError(f"{self.name}: signing key must be 32 bytes, not {len(signing_key)}")
            conn.setup_signing(bytes(signing_key), sign_outgoing=True)
        log.info("%s: opened %s", self.name, self.connection)
        return conn

    # -- the reader thread ---------------------------------------------------

    def _run(self) -> None:
        while not self._closing.is_set():
            try:
                self._pump()
            except OSError as exc:  # socket errors, failed reconnections
                self.counters.io_errors += 1
                log.debug("%s: connection error: %s", self.name, exc)
                self._closing.wait(RECONNECT_BACKOFF_S)
            except Exception:  # noqa: BLE001 - a bug in one message must not end the link; it is logged
                self.counters.handler_errors += 1
                log.exception("%s: error handling input", self.name)
            self._periodic(time.monotonic())

    def _pump(self) -> None:
        """Wait up to `RECV_POLL_S` for input, then handle what has arrived."""
        fd = self._readable_fd()
        if fd is None:  # disconnected; the next recv reconnects
            self._closing.wait(RECONNECT_BACKOFF_S)
        else:
            select.select([fd], [], [], RECV_POLL_S)
        for _ in range(MAX_DRAIN):
            with self._io_lock:
                msg = self._conn.recv_msg()
            if msg is None:
                return
            self._dispatch(msg, time.monotonic())

    def _readable_fd(self):
        conn = self._conn
        if isinstance(conn, mavutil.mavtcp):
            # pymavlink's TCP reconnect opens a new socket but leaves the old fd in conn.fd
            fd = None if conn.port is None else conn.port.fileno()
            if fd is not None and conn.port is not self._socket:
                if self._socket is not None:
                    self._on_reconnect()
                self._socket = conn.port
            conn.fd = fd
        return conn.fd

    def _on_reconnect(self) -> None:
        """A new TCP connection: the server may treat it as a new client, so ask for rates and home again."""
        self.counters.reconnects += 1
        log.info("%s: reconnected to %s", self.name, self.connection)
        self._requests.reset(time.monotonic())

    def _dispatch(self, msg, now: float) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA" or kind.startswith("UNKNOWN"):
            self.counters.bad_data += 1
            return
        if msg.get_srcSystem() != self.sysid:
            self.counters.foreign_system += 1
            return
        self.counters.received += 1
        self._heard(now)
        self._requests.streams_seen.add(kind)
        if kind in _MISSION_MESSAGES:
            inbox = self._mission_inbox
            if inbox is not None:
                inbox.put(msg)
        handler = self._handlers.get(kind)
        if handler is not None:
            handler(msg, now)

    def _heard(self, now: float) -> None:
        first = self._state.last_heard is None
        self._update(last_heard=now)
        if first or self._lost:
            kind = "connected" if first else "back"
            if self._lost:
                self._lost = False
                log.info("%s: link back", self.name)
            self.events.put(LinkEvent(kind, now))
            self._requests.reset(now)

    def _periodic(self, now: float) -> None:
        last = self._state.last_heard
        if last is not None and not self._lost and now - last > LINK_LOST_S:
            self._lost = True
            self.counters.lost += 1
            log.warning("%s: link lost (silent for %.1f s)", self.name, now - last)
            self.events.put(LinkEvent("lost", now))
        if now >= self._next_heartbeat_s:
            self._next_heartbeat_s = now + HEARTBEAT_PERIOD_S
            self._send_quietly(self._heartbeat_msg())
            self.counters.heartbeats_sent += 1
        if not self._lost:
            self._ask_rates(now)
            self._ask_home(now)

    def _ask_rates(self, now: float) -> None:
        req = self._requests
        if req.rates_attempts >= RATE_ATTEMPTS or now < req.rates_next_s:
            return
        if req.rates_attempts > 0 and _CONFIRMING_STREAMS <= req.streams_seen:
            req.rates_attempts = RATE_ATTEMPTS  # every stream arrives: done
            return
        req.rates_attempts += 1
        req.rates_next_s = now + RATE_RETRY_S
        req.streams_seen = set()
        for msg_id, hz in STREAM_RATES_HZ.items():
            self._send_quietly(
                self._command_msg(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, [msg_id, 1e6 / hz, 0, 0, 0, 0, 0])
            )

    def _ask_home(self, now: float) -> None:
        req = self._requests
        if not req.home_wanted or now < req.home_next_s:
            return
        req.home_next_s = now + HOME_RETRY_S
        self._send_quietly(
            self._command_msg(
                mavlink.MAV_CMD_REQUEST_MESSAGE, 0, [mavlink.MAVLINK_MSG_ID_HOME_POSITION, 0, 0, 0, 0, 0, 0]
            )
        )

    # -- message handlers (reader thread) ------------------------------------

    def _message_handlers(self):
        return {
            "HEARTBEAT": self._on_heartbeat,
            "GLOBAL_POSITION_INT": self._on_global_position,
            "LOCAL_POSITION_NED": self._on_local_position,
            "ATTITUDE": self._on_attitude,
            "HOME_POSITION": self._on_home,
            "SYSTEM_TIME": self._on_system_time,
            "MISSION_CURRENT": lambda m, now: self._update(mission_current=m.seq),
            "MISSION_ITEM_REACHED": lambda m, now: self._update(last_reached=m.seq),
            "OBSTACLE_DISTANCE": self._on_obstacle,
            "COMMAND_ACK": self._on_command_ack,
            "STATUSTEXT": lambda m, now: log.info("%s: STATUSTEXT %s", self.name, m.text),
        }

    def _on_heartbeat(self, msg, now: float) -> None:
        if msg.type in _NOT_AUTOPILOTS or msg.autopilot == mavlink.MAV_AUTOPILOT_INVALID:
            return  # another companion or GCS using the vehicle's system id
        hb = Heartbeat(
            time_s=now, armed=bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED), base_mode=msg.base_mode,
            custom_mode=msg.custom_mode, system_status=msg.system_status, mav_type=msg.type,
        )  # fmt: skip
        self._update(heartbeat=hb)

    def _refuse(self, msg, why: str) -> None:
        """Count (and log at debug level) a message whose values cannot be true; the state keeps the last good one."""
        self.counters.bad_values += 1
        log.debug("%s: %s refused: %s", self.name, msg.get_type(), why)

    def _on_global_position(self, msg, now: float) -> None:
        if msg.lat == 0 and msg.lon == 0:
            return  # no fix yet
        if not _on_globe(msg.lat, msg.lon):
            self._refuse(msg, f"lat/lon {msg.lat}/{msg.lon} (1e-7 deg) off the globe")
            return
        pos = GlobalPosition.from_msg(msg, now)
        heading = self._state.heading_deg if self._state.heading_deg is not None else pos.heading_deg
        self._update(position=pos, heading_deg=heading)

    def _on_local_position(self, msg, now: float) -> None:
        if not all(math.isfinite(v) for v in (msg.x, msg.y, msg.z)):
            self._refuse(msg, f"x/y/z {msg.x}/{msg.y}/{msg.z} not finite")
            return
        self._update(local=LocalPosition(now, msg.x, msg.y, msg.z))

    def _on_attitude(self, msg, now: float) -> None:
        if not math.isfinite(msg.yaw) or abs(msg.yaw) > 4 * math.pi:
            self._refuse(msg, f"yaw {msg.yaw} rad")
            return
        rate = math.degrees(msg.yawspeed) if math.isfinite(msg.yawspeed) else 0.0
        self._update(heading_deg=math.degrees(msg.yaw) % 360.0, yaw_rate_dps=rate, heading_time_s=now)

    def _on_home(self, msg, now: float) -> None:
        if not _on_globe(msg.latitude, msg.longitude):
            self._refuse(msg, f"lat/lon {msg.latitude}/{msg.longitude} (1e-7 deg) off the globe")
            return
        self._requests.home_wanted = False
        self._update(home=Home(now, msg.latitude / 1e7, msg.longitude / 1e7, msg.altitude / 1000.0))

    def _on_system_time(self, msg, now: float) -> None:
        if msg.time_unix_usec > 0:  # 0: the vehicle has no UNIX time (no GPS)
            self.clock.update(msg.time_unix_usec / 1e6, now)

    def _on_obstacle(self, msg, now: float) -> None:
        reading = ObstacleReading.from_msg(msg, self._state, now, self.clock.now(now))
        while True:
            try:
                self.obstacles.put_nowait(reading)
                return
            except queue.Full:
                try:
                    self.obstacles.get_nowait()
                    self.counters.obstacles_dropped += 1
                except queue.Empty:
                    pass

    def _on_command_ack(self, msg, now: float) -> None:
        waiting = self._ack_inbox
        if waiting is not None and waiting[0] == msg.command:
            if getattr(msg, "target_system", 0) in (0, self.endpoints.own_system):
                waiting[1].put(msg)
        elif msg.result != mavlink.MAV_RESULT_ACCEPTED:
            log.debug("%s: %s answered %s", self.name, command_name(msg.command), mav_result_name(msg.result))

    def _update(self, **changes) -> None:
        self._state = replace(self._state, **changes)
        with self._changed:
            self._changed.notify_all()

    # -- helpers for the blocking operations ---------------------------------

    def _wait_until(self, predicate, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        with self._changed:
            while not predicate(self._state):
                remaining = deadline - time.monotonic()
                if remaining <= 0 or self._closing.is_set():
                    return predicate(self._state)
                # positions go stale without any message: wake up at least every RECV_POLL_S
                self._changed.wait(min(remaining, RECV_POLL_S * 4))
        return True

    def _run_transfer(self, machine, timeout_s: float) -> None:
        """Drive a mission state machine with the messages the reader routes here, until done or timeout."""
        with self._mission_lock:
            inbox: queue.Queue = queue.Queue()
            self._mission_inbox = inbox
            try:
                start = time.monotonic()
                self._send_all(machine.start(start))
                while not machine.done:
                    now = time.monotonic()
                    if self._closing.is_set():
                        raise LinkError(f"{self.name}: link closed during a mission transfer")
                    if now - start >= timeout_s:
                        return
                    try:
                        msg = inbox.get(timeout=min(TRANSFER_POLL_S, start + timeout_s - now))
                        self._send_all(machine.on_message(msg, time.monotonic()))
                    except queue.Empty:
                        pass
                    self._send_all(machine.poll(time.monotonic()))
            finally:
                self._mission_inbox = None

    def _await_ack(self, inbox: queue.Queue, timeout_s: float) -> int | None:
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None
            try:
                ack = inbox.get(timeout=remaining)
            except queue.Empty:
                return None
            if ack.result != mavlink.MAV_RESULT_IN_PROGRESS:
                return ack.result
            deadline = time.monotonic() + timeout_s

    def _accepted(self, what: str, result: int) -> None:
        if result != mavlink.MAV_RESULT_ACCEPTED:
            raise CommandRejected(self.name, what, result)

    # -- sending --------------------------------------------------------------

    def _send_all(self, msgs) -> None:
        for msg in msgs:
            self._send(msg)

    def _send(self, msg) -> None:
        """Send one message; raise `LinkError` if the link is closed.

        A socket error is counted, not raised: the message is as good as lost on
        the wire, and every protocol here resends on its own timeouts.
        """
        if self._closing.is_set():
            raise LinkError(f"{self.name}: link is closed")
        with self._io_lock:  # also keeps the counters exact: two threads send
            try:
                self._conn.mav.send(msg)
                self.counters.sent += 1
            except OSError as exc:
                self.counters.io_errors += 1
                log.debug("%s: sending %s failed: %s", self.name, msg.get_type(), exc)

    def _send_quietly(self, msg) -> None:
        """`_send` for the reader thread, which stops on its own when the link closes."""
        try:
            self._send(msg)
        except LinkError:
            pass

    def _heartbeat_msg(self):
        return mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE, 3
        )

    def _command_msg(self, command: int, confirmation: int, p: Sequence[float]):
        return mavlink.MAVLink_command_long_message(
            self.sysid, AUTOPILOT_COMPONENT, command, confirmation, *p
        )
