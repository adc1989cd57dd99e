"""One MAVLink link to one vehicle: its reader, a state snapshot, blocking operations.

`VehicleLink` opens any pymavlink connection string (``tcp:``, ``udpin:``,
``udpout:``, a serial device), and has a reader (on a thread of its own, or on
a thread it shares with other links of the companion: `ReaderLoop`) that

* receives every message, drops and counts garbage and messages from other
  system ids (`companion.mavlink.reader`);
* keeps a `VehicleState` snapshot: heartbeat, global and local position,
  heading, home, mission progress, the fleet clock (SYSTEM_TIME), refusing
  values that cannot be true (`companion.mavlink.telemetry`);
* sends the companion's own HEARTBEAT at 1 Hz, and asks for message rates and
  HOME_POSITION when the vehicle is first heard and again when the link comes
  back after `LINK_LOST_S` of silence;
* puts `LinkEvent` ("connected", "lost", "back") on ``events`` and every
  OBSTACLE_DISTANCE, with the pose at that moment, on ``obstacles``;
* routes mission-protocol messages (`companion.mavlink.mission_client`) and
  COMMAND_ACKs (`companion.mavlink.commands`) to the operation waiting for them.

The blocking operations (`wait_heartbeat`, `upload_mission`, `command_long`,
`set_mode_until_accepted`, ...) are called from the daemon's own per-fish
thread; one mission transfer and one command run at a time per link. All
access to the pymavlink connection (receive and send) goes through one
`companion.mavlink.connection.Connection`, which serialises it.
"""

from __future__ import annotations

import queue
import time
from collections.abc import Callable, Sequence

from companion.mavlink import AUTOPILOT_COMPONENT, COMPANION_COMPONENT, mavlink
from companion.mavlink.commands import (  # noqa: F401 - COMMAND_*, MODE_RETRY_S and the names are re-exported
    COMMAND_RETRIES,
    COMMAND_TIMEOUT_S,
    MODE_RETRY_S,
    CommandClient,
    CommandLinkLost,
    CommandRejected,
    CommandSuperseded,
    CommandTimeout,
    command_name,
    mav_result_name,
)
from companion.mavlink.connection import (  # noqa: F401 - the timing constants are re-exported
    RECONNECT_BACKOFF_S,
    RECV_POLL_S,
    Connection,
    LinkCounters,
    LinkError,
)
from companion.mavlink.fleet_clock import FleetClock
from companion.mavlink.mission import (
    GCS_SYSTEM,
    Endpoints,
    MissionDownloadError,
    MissionItem,
    MissionUploadError,
    UploadResult,
)
from companion.mavlink.mission_client import MISSION_MESSAGES, TRANSFER_POLL_S, MissionClient  # noqa: F401
from companion.mavlink.reader import (  # noqa: F401 - the timing constants and stream rates are re-exported
    HEARTBEAT_PERIOD_S,
    HOME_RETRY_S,
    LINK_LOST_S,
    MAX_DRAIN,
    RATE_ATTEMPTS,
    RATE_RETRY_S,
    STREAM_RATES_HZ,
    ConnectRequests,
    Reader,
    ReaderLoop,
)
from companion.mavlink.telemetry import OBSTACLE_QUEUE_SIZE, Telemetry  # noqa: F401
from companion.mavlink.vehicle_state import (  # noqa: F401 - POSITION_STALE_S is re-exported
    POSITION_STALE_S,
    GlobalPosition,
    Heartbeat,
    Home,
    LinkEvent,
    LocalPosition,
    ObstacleReading,
    VehicleState,
)

__all__ = [
    "VehicleLink", "VehicleState", "Heartbeat", "GlobalPosition", "LocalPosition", "Home",
    "ObstacleReading", "LinkEvent", "FleetClock", "LinkError", "CommandRejected",
    "CommandTimeout", "CommandLinkLost", "CommandSuperseded", "MissionUploadError", "MissionDownloadError", "UploadResult",
]  # fmt: skip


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
    on_position
        Called on the reader thread with each new position and the fleet clock then (None before the
        first SYSTEM_TIME): for what must not wait for the caller's next look at `state`.
    readers
        The `ReaderLoop` to read this link on, shared with other links (a companion's fish); None: one of
        its own, closed with the link.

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
        on_position: Callable[[GlobalPosition, float | None], None] | None = None,
        readers: ReaderLoop | None = None,
    ) -> None:
        self.connection = connection
        self.sysid = sysid
        self.name = name or f"fish {sysid}"
        self.endpoints = Endpoints(sysid, AUTOPILOT_COMPONENT, source_system, source_component)
        self.counters = LinkCounters()
        self._conn = Connection(
            connection, self.endpoints, name=self.name, counters=self.counters, baud=baud,
            retries=connect_retries, signing_key=signing_key,
        )  # fmt: skip
        requests = ConnectRequests(sysid)
        self._telemetry = Telemetry(sysid, self.name, self.counters, self._conn.closing, requests.home_arrived,
                                    on_position)
        self._commands = CommandClient(self.name, self.endpoints, self._conn, self._telemetry,
                                       lost=lambda: self._reader.lost)
        self._missions = MissionClient(self.name, self.endpoints, self._conn)
        handlers = {
            **self._telemetry.handlers(),
            **dict.fromkeys(MISSION_MESSAGES, self._missions.deliver),
            "COMMAND_ACK": self._commands.on_ack,
        }
        self._reader = Reader(sysid, self.name, self._conn, self._telemetry, requests, self.counters, handlers,
                              on_lost=self._commands.on_link_lost)
        self.events: queue.Queue[LinkEvent] = self._reader.events
        self.obstacles: queue.Queue[ObstacleReading] = self._telemetry.obstacles
        self.clock: FleetClock = self._telemetry.clock
        self._own_loop = readers is None
        self._loop = ReaderLoop(f"mavlink-{self.name}") if readers is None else readers
        self._loop.add(self._reader)

    # -- public: state ------------------------------------------------------

    @property
    def state(self) -> VehicleState:
        """The latest snapshot (replaced, never mutated, by the reader thread)."""
        return self._telemetry.state

    @property
    def position_valid(self) -> bool:
        return self.state.position_valid_at(time.monotonic())

    @property
    def lost(self) -> bool:
        """Whether the vehicle has been silent for more than `LINK_LOST_S` (False before it is first heard)."""
        return self._reader.lost

    def fleet_time(self) -> float | None:
        """The fleet clock now: the vehicle's UNIX time (SYSTEM_TIME), None before the first SYSTEM_TIME."""
        return self.clock.now(time.monotonic())

    def foreign_autopilots(self) -> tuple[int, ...]:
        """The system ids of the autopilots heard on this link that are not the fish (sorted)."""
        return tuple(sorted(self._reader.foreign_autopilots.copy()))  # copy(): one step under the GIL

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
        if not self._telemetry.wait_until(lambda s: s.heartbeat is not None, timeout_s):
            raise LinkError(f"{self.name}: no HEARTBEAT from system {self.sysid} on {self.connection} within {timeout_s} s")
        return self.state.heartbeat

    def wait_position(self, timeout_s: float) -> VehicleState:
        """Block until the position is valid (home known, positions arriving); return the state.

        Raises
        ------
        LinkError
            If it is not valid within ``timeout_s``; the message says what is missing.
        """
        if not self._telemetry.wait_until(lambda s: s.position_valid_at(time.monotonic()), timeout_s):
            s = self.state
            missing = "HOME_POSITION" if s.home is None else "a fresh position"
            raise LinkError(f"{self.name}: position not valid within {timeout_s} s (no {missing})")
        return self.state

    # -- public: missions (see MissionClient) --------------------------------

    def upload_mission(self, items: Sequence[MissionItem], timeout_s: float = 30.0) -> UploadResult:
        """Upload a whole mission; the outcome, not an exception, for a failed upload (`MissionClient.upload`)."""
        return self._missions.upload(items, timeout_s)

    def check_upload(self, result: UploadResult) -> UploadResult:
        """``result`` if it is ok; otherwise raise `MissionUploadError` naming the fish and the error."""
        return self._missions.check(result)

    def download_mission(self, timeout_s: float = 30.0) -> list[MissionItem]:
        """Download the vehicle's mission; raise `MissionDownloadError` if that fails (`MissionClient.download`)."""
        return self._missions.download(timeout_s)

    def download_fence(self, timeout_s: float = 10.0) -> list[MissionItem]:
        """Download the vehicle's geofence items (`MAV_MISSION_TYPE_FENCE`); `MissionDownloadError` if that fails."""
        return self._missions.download(timeout_s, mavlink.MAV_MISSION_TYPE_FENCE)

    def upload_fence(self, items: Sequence[MissionItem], timeout_s: float = 30.0) -> UploadResult:
        """Upload geofence items, leaving the mission alone; the outcome, as `upload_mission` gives it."""
        return self._missions.upload(items, timeout_s, mavlink.MAV_MISSION_TYPE_FENCE)

    # -- public: commands (see CommandClient) --------------------------------

    def command_long(
        self, command: int, params: Sequence[float] = (), *, retries: int = COMMAND_RETRIES,
        timeout_s: float = COMMAND_TIMEOUT_S,
    ) -> int:  # fmt: skip
        """Send COMMAND_LONG with retries; return the COMMAND_ACK result (`CommandClient.command_long`)."""
        return self._commands.command_long(command, params, retries=retries, timeout_s=timeout_s)

    def arm(self, arm: bool = True) -> None:
        """Arm (or disarm) the vehicle; raise `CommandRejected` unless accepted."""
        self._commands.arm(arm)

    def set_mode(self, custom_mode: int) -> None:
        """Set an ArduSub mode; raise `CommandRejected` unless accepted (`CommandClient.set_mode`)."""
        self._commands.set_mode(custom_mode)

    def brake(self) -> None:
        """Ask for POSHOLD once (MAV_CMD_DO_SET_MODE) and return at once: for a caller that must not wait
        for the answer, nor for a command another thread is waiting on (its `set_mode` confirms). A
        setting off under way sends nothing more (`setting_off`)."""
        self._commands.brake()

    def setting_off(self):
        """A block of commands that set the vehicle off, ended by a brake (`CommandClient.setting_off`)."""
        return self._commands.setting_off()

    def set_mode_until_accepted(self, custom_mode: int, timeout_s: float) -> int:
        """Ask for a mode until accepted; the attempts made (`CommandClient.set_mode_until_accepted`)."""
        return self._commands.set_mode_until_accepted(custom_mode, timeout_s)

    def start_mission(self) -> None:
        """MAV_CMD_MISSION_START from the first item; raise `CommandRejected` unless accepted."""
        self._commands.start_mission()

    def set_current(self, seq: int, timeout_s: float = 2.0) -> None:
        """Make ``seq`` the current mission item (`CommandClient.set_current`)."""
        self._commands.set_current(seq, timeout_s)

    def close(self) -> None:
        """Stop reading and close the connection (idempotent; `Connection.close`)."""
        if self._conn.closing.is_set():
            return
        self._conn.closing.set()
        self._loop.remove(self._reader)
        if self._own_loop:
            self._loop.close()
        self._conn.close()
        self._telemetry.wake_waiters()

    def __enter__(self) -> VehicleLink:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
