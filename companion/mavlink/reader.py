"""The reader thread of one link: every message in, the link's own periodic traffic out.

The reader

* receives every message (``select`` then reads until empty), drops and
  counts garbage (pymavlink ``BAD_DATA``) and messages from other system ids
  (noting the ids of the autopilots among them: a vehicle whose system id was
  never set to the fish's), and hands the rest to their handlers (telemetry, COMMAND_ACKs, the mission
  protocol);
* sends the companion's own HEARTBEAT at 1 Hz (MAV_TYPE_ONBOARD_CONTROLLER,
  MAV_AUTOPILOT_INVALID, component 191);
* asks for message rates (SET_MESSAGE_INTERVAL) and HOME_POSITION
  (MAV_CMD_REQUEST_MESSAGE) when the vehicle is first heard and again when the
  link comes back after `LINK_LOST_S` of silence;
* puts `LinkEvent` ("connected", "lost", "back") on ``events``, and on a loss
  tells the command waiting for an answer that none will come.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from companion.mavlink import mavlink
from companion.mavlink.commands import command_long_msg
from companion.mavlink.connection import RECONNECT_BACKOFF_S, Connection, LinkCounters
from companion.mavlink.telemetry import Telemetry, is_autopilot
from companion.mavlink.vehicle_state import LinkEvent

log = logging.getLogger(__name__)

LINK_LOST_S = 3.0
"""Silence after which the link counts as lost."""
HEARTBEAT_PERIOD_S = 1.0
"""Period of the companion's own HEARTBEAT."""
HOME_RETRY_S = 2.0
"""HOME_POSITION is asked for again this often until it arrives (ArduSub has none before the EKF origin)."""
RATE_RETRY_S = 2.0
"""SET_MESSAGE_INTERVAL requests are repeated this often until every stream has been seen ..."""
RATE_ATTEMPTS = 5
"""... at most this many times per (re)connection."""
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


@dataclass
class ConnectRequests:
    """What the reader still has to ask the vehicle for after a (re)connection: message rates and home."""

    target_system: int
    rates_attempts: int = RATE_ATTEMPTS  # nothing to do until the vehicle is heard
    rates_next_s: float = 0.0
    streams_seen: set[str] = field(default_factory=set)
    home_wanted: bool = False
    home_next_s: float = 0.0

    def reset(self, now: float) -> None:
        self.rates_attempts, self.rates_next_s = 0, now
        self.streams_seen = set()
        self.home_wanted, self.home_next_s = True, now

    def home_arrived(self) -> None:
        self.home_wanted = False

    def due(self, now: float) -> list:
        """The requests to send now: SET_MESSAGE_INTERVAL for every stream, then HOME_POSITION."""
        return self._rates(now) + self._home(now)

    def _rates(self, now: float) -> list:
        if self.rates_attempts >= RATE_ATTEMPTS or now < self.rates_next_s:
            return []
        if self.rates_attempts > 0 and _CONFIRMING_STREAMS <= self.streams_seen:
            self.rates_attempts = RATE_ATTEMPTS  # every stream arrives: done
            return []
        self.rates_attempts += 1
        self.rates_next_s = now + RATE_RETRY_S
        self.streams_seen = set()
        interval = mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
        return [
            command_long_msg(self.target_system, interval, 0, [msg_id, 1e6 / hz, 0, 0, 0, 0, 0])
            for msg_id, hz in STREAM_RATES_HZ.items()
        ]

    def _home(self, now: float) -> list:
        if not self.home_wanted or now < self.home_next_s:
            return []
        self.home_next_s = now + HOME_RETRY_S
        return [
            command_long_msg(
                self.target_system, mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                [mavlink.MAVLINK_MSG_ID_HOME_POSITION, 0, 0, 0, 0, 0, 0],
            )
        ]  # fmt: skip


class Reader:
    """The reader thread of one link (see the module docstring); `start` it once, `join` it after closing.

    Parameters
    ----------
    sysid, name
        The vehicle's system id (messages from others are dropped) and how logs name it.
    conn
        The connection to read from and send on; the thread ends when it is ``closing``.
    telemetry
        The state that records when the vehicle was last heard.
    requests
        The rate and home requests to repeat after each (re)connection.
    counters
        The link's counters.
    handlers
        The handler of each message kind: ``handler(msg, now)``, called on this thread.
    on_lost
        Called on this thread when the link goes lost, after its event is queued.
    """

    def __init__(
        self, sysid: int, name: str, conn: Connection, telemetry: Telemetry, requests: ConnectRequests,
        counters: LinkCounters, handlers, on_lost: Callable[[], None] = lambda: None,
    ) -> None:  # fmt: skip
        self.sysid = sysid
        self.name = name
        self.events: queue.Queue[LinkEvent] = queue.Queue()
        self.lost = False
        self.counters = counters
        self.foreign_autopilots: set[int] = set()  # system ids of other autopilots heard on this link
        self._conn = conn
        self._telemetry = telemetry
        self._requests = requests
        self._handlers = handlers
        self._on_lost = on_lost
        self._next_heartbeat_s = 0.0
        self._thread = threading.Thread(target=self._run, name=f"mavlink-{name}", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def join(self, timeout_s: float) -> None:
        self._thread.join(timeout=timeout_s)

    def _run(self) -> None:
        while not self._conn.closing.is_set():
            try:
                self._pump()
            except OSError as exc:  # socket errors, failed reconnections
                self.counters.io_errors += 1
                log.debug("%s: connection error: %s", self.name, exc)
                self._conn.closing.wait(RECONNECT_BACKOFF_S)
            except Exception:  # noqa: BLE001 - a bug in one message must not end the link; it is logged
                self.counters.handler_errors += 1
                log.exception("%s: error handling input", self.name)
            self._periodic(time.monotonic())

    def _pump(self) -> None:
        """Wait for input, then handle what has arrived."""
        if self._conn.wait_for_input():
            self._on_reconnect()
        handled = 0
        while handled < MAX_DRAIN:
            msgs = self._conn.recv_msgs()
            if not msgs:
                return
            for msg in msgs:
                self._dispatch(msg, time.monotonic())
            handled += len(msgs)

    def _on_reconnect(self) -> None:
        """A new TCP connection: the server may treat it as a new client, so ask for rates and home again."""
        self.counters.reconnects += 1
        log.info("%s: reconnected to %s", self.name, self._conn.connection)
        self._requests.reset(time.monotonic())

    def _dispatch(self, msg, now: float) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA" or kind.startswith("UNKNOWN"):
            self.counters.bad_data += 1
            return
        if msg.get_srcSystem() != self.sysid:
            self.counters.foreign_system += 1
            if kind == "HEARTBEAT" and is_autopilot(msg):  # a vehicle whose system id is not the fish's
                self.foreign_autopilots.add(msg.get_srcSystem())
            return
        self.counters.received += 1
        self._heard(now)
        self._requests.streams_seen.add(kind)
        handler = self._handlers.get(kind)
        if handler is not None:
            handler(msg, now)

    def _heard(self, now: float) -> None:
        first = self._telemetry.state.last_heard is None
        self._telemetry.update(last_heard=now)
        if first or self.lost:
            kind = "connected" if first else "back"
            if self.lost:
                self.lost = False
                log.info("%s: link back", self.name)
            self.events.put(LinkEvent(kind, now))
            self._requests.reset(now)

    def _periodic(self, now: float) -> None:
        last = self._telemetry.state.last_heard
        if last is not None and not self.lost and now - last > LINK_LOST_S:
            self.lost = True
            self.counters.lost += 1
            log.warning("%s: link lost (silent for %.1f s)", self.name, now - last)
            self.events.put(LinkEvent("lost", now))
            self._on_lost()
        if now >= self._next_heartbeat_s:
            self._next_heartbeat_s = now + HEARTBEAT_PERIOD_S
            self._conn.send_quietly(_heartbeat_msg())
            self.counters.heartbeats_sent += 1
        if not self.lost:
            for msg in self._requests.due(now):
                self._conn.send_quietly(msg)


def _heartbeat_msg():
    """The companion's own HEARTBEAT: an onboard controller, not an autopilot."""
    return mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE, 3
    )
