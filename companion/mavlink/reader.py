"""The reader of each link: every message in, the link's own periodic traffic out.

The reader of a link, run with those of the other links on one thread (`ReaderLoop`),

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
import select
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from companion.mavlink import mavlink
from companion.mavlink.commands import command_long_msg
from companion.mavlink.connection import RECONNECT_BACKOFF_S, RECV_POLL_S, Connection, LinkCounters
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
UNSELECTABLE = -1
"""`Reader.fd` of a connection pymavlink gives no file descriptor for (a serial port on Windows): it is
read at every turn of the loop."""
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
    """What one link's reader does (see the module docstring); a `ReaderLoop` runs it.

    Parameters
    ----------
    sysid, name
        The vehicle's system id (messages from others are dropped) and how logs name it.
    conn
        The connection to read from and send on; the loop leaves it alone once it is ``closing``.
    telemetry
        The state that records when the vehicle was last heard.
    requests
        The rate and home requests to repeat after each (re)connection.
    counters
        The link's counters.
    handlers
        The handler of each message kind: ``handler(msg, now)``, called on the loop's thread.
    on_lost
        Called on the loop's thread when the link goes lost, after its event is queued.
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
        self.conn = conn
        self._telemetry = telemetry
        self._requests = requests
        self._handlers = handlers
        self._on_lost = on_lost
        self._next_heartbeat_s = 0.0
        self._quiet_until_s = 0.0  # after a connection error, nothing is read before this

    def fd(self, now: float) -> int | None:
        """The file descriptor to wait on, `UNSELECTABLE` for a connection without one, None while there
        is nothing to read (disconnected, closing, pausing after an error); notices a new TCP
        connection (`_on_reconnect`)."""
        if not self._readable(now):
            return None
        fd, reconnected = self.conn.readable_fd()
        if reconnected:
            self._on_reconnect()
        return UNSELECTABLE if fd is None else fd

    def turn(self) -> None:
        """Handle what has arrived (at most `MAX_DRAIN` messages); a connection error pauses the reading
        for `RECONNECT_BACKOFF_S`, a failing handler is logged: neither ends the link."""
        try:
            self._pump()
        except OSError as exc:  # socket errors; a TCP link is left to the loop's reconnections
            self.counters.io_errors += 1
            log.debug("%s: connection error: %s", self.name, exc)
            self._quiet_until_s = time.monotonic() + RECONNECT_BACKOFF_S
        except Exception:  # noqa: BLE001 - a bug in one message must not end the link; it is logged
            self.counters.handler_errors += 1
            log.exception("%s: error handling input", self.name)

    def _readable(self, now: float) -> bool:
        """Whether the link may be read now (connected, not pausing after an error)."""
        return now >= self._quiet_until_s and not self.conn.closing.is_set() and not self.conn.disconnected

    def reconnect(self) -> None:
        """One attempt to connect a TCP link the vehicle dropped (on the loop's reconnecting thread)."""
        try:
            self.conn.reconnect()
        except OSError as exc:
            self.counters.io_errors += 1
            log.debug("%s: reconnecting to %s: %s", self.name, self.conn.connection, exc)

    def _pump(self) -> None:
        handled = 0
        while handled < MAX_DRAIN:
            msgs, drained = self.conn.recv_msgs()
            for msg in msgs:
                self._dispatch(msg, time.monotonic())
            handled += len(msgs)
            if drained or not msgs:
                return

    def _on_reconnect(self) -> None:
        """A new TCP connection: the server may treat it as a new client, so ask for rates and home again."""
        self.counters.reconnects += 1
        log.info("%s: reconnected to %s", self.name, self.conn.connection)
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

    def periodic(self, now: float) -> None:
        """The link's own traffic and its loss: heartbeat, rate and home requests, "lost" after silence."""
        if self.conn.closing.is_set():
            return
        last = self._telemetry.state.last_heard
        if last is not None and not self.lost and now - last > LINK_LOST_S:
            if self._readable(now):
                # silence is judged from the socket: the loop may have been held up elsewhere meanwhile
                # (other links' handlers, a thread starved of the interpreter) while this link's input waited
                self.turn()
                last = self._telemetry.state.last_heard
            if now - last > LINK_LOST_S:
                self.lost = True
                self.counters.lost += 1
                log.warning("%s: link lost (silent for %.1f s)", self.name, now - last)
                self.events.put(LinkEvent("lost", now))
                self._on_lost()
        if now >= self._next_heartbeat_s:
            self._next_heartbeat_s = now + HEARTBEAT_PERIOD_S
            self.conn.send_quietly(_heartbeat_msg())
            self.counters.heartbeats_sent += 1
        if not self.lost:
            for msg in self._requests.due(now):
                self.conn.send_quietly(msg)


class ReaderLoop:
    """One thread that reads every link added to it, and one that connects the dropped TCP links again.

    A thread per link was 64 threads in a 64-fish companion, each woken 30 to 50
    times a second to read a few messages, each waiting its turn for the
    interpreter at every wake-up behind the fish's and the guard's threads: a
    link's telemetry then queued for a second and more. One thread waits on all
    the links at once (``select``) and reads every link that has input at each
    wake-up. A connection attempt can block for seconds on a host that does not
    answer, so it has a thread of its own.

    Parameters
    ----------
    name
        How the threads are named.
    """

    def __init__(self, name: str = "mavlink") -> None:
        self._readers: dict[Reader, None] = {}  # in the order added
        self._lock = threading.RLock()  # held over a turn: `remove` returns once its reader is out of it
        self._stop = threading.Event()
        self._wake_r, self._wake_w = socket.socketpair()  # `add` wakes the thread's select with a byte
        self._wake_r.setblocking(False)
        self._threads = [
            threading.Thread(target=self._read, name=f"{name}-reader", daemon=True),
            threading.Thread(target=self._reconnect, name=f"{name}-reconnect", daemon=True),
        ]
        for thread in self._threads:
            thread.start()

    def add(self, reader: Reader) -> None:
        """Read ``reader``'s link from the next turn on (at once: the thread's wait is cut short)."""
        with self._lock:
            self._readers[reader] = None
        self._wake()

    def remove(self, reader: Reader) -> None:
        """Stop reading ``reader``'s link; when this returns, none of its handlers is running."""
        with self._lock:
            self._readers.pop(reader, None)

    def close(self, timeout_s: float = 5.0) -> None:
        """Stop both threads (idempotent)."""
        self._stop.set()
        self._wake()
        for thread in self._threads:
            if thread is not threading.current_thread():
                thread.join(timeout=timeout_s)
        self._wake_r.close()
        self._wake_w.close()

    def _wake(self) -> None:
        try:
            self._wake_w.send(b"w")
        except OSError:  # closed, or a full buffer: the thread is awake either way
            pass

    def _read(self) -> None:
        next_periodic_s = 0.0
        while not self._stop.is_set():
            waiting, polled = self._waiting(time.monotonic())
            ready = self._select(waiting)
            with self._lock:
                for reader in ready + polled:
                    if reader in self._readers:  # not removed while the thread waited
                        reader.turn()
                now = time.monotonic()
                if now >= next_periodic_s:
                    next_periodic_s = now + RECV_POLL_S
                    for reader in self._readers:
                        reader.periodic(now)

    def _waiting(self, now: float) -> tuple[dict[int, Reader], list[Reader]]:
        """The readers to wait on (fd -> reader) and those to read at every turn (no fd)."""
        waiting: dict[int, Reader] = {}
        polled: list[Reader] = []
        with self._lock:
            for reader in self._readers:
                fd = reader.fd(now)
                if fd == UNSELECTABLE:
                    polled.append(reader)
                elif fd is not None:
                    waiting[fd] = reader
        return waiting, polled

    def _select(self, waiting: dict[int, Reader]) -> list[Reader]:
        """The readers of ``waiting`` with input, after at most `RECV_POLL_S` (less when woken)."""
        wake = self._wake_r.fileno()
        try:
            ready, _, _ = select.select([wake, *waiting], [], [], RECV_POLL_S)
        except (OSError, ValueError) as exc:  # a socket closed under the loop: the next turn leaves it out
            log.debug("select: %s", exc)
            self._stop.wait(RECV_POLL_S)
            return []
        if wake in ready:
            try:
                self._wake_r.recv(4096)
            except OSError:
                pass
        return [waiting[fd] for fd in ready if fd != wake]

    def _reconnect(self) -> None:
        while not self._stop.wait(RECONNECT_BACKOFF_S):
            with self._lock:
                dropped = [reader for reader in self._readers if reader.conn.disconnected]
            for reader in dropped:  # outside the lock: an attempt may block for seconds
                reader.reconnect()


def _heartbeat_msg():
    """The companion's own HEARTBEAT: an onboard controller, not an autopilot."""
    return mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE, 3
    )
