"""The pymavlink connection of one link: opening (with MAVLink 2 signing), receiving, sending, closing.

Receiving and sending each take a lock of their own: pymavlink's encoder and
parser are not thread-safe, but they share no state, and a socket may be read
and written at once. A sender that waits its turn for the interpreter in the
middle of a send (the socket call lets go of it) then holds up no reader, and
so no other link of the reader's thread. With MAVLink 2 signing they do share
the signing timestamp (each received message can raise the one sent next), so
a signed link has one lock for both.
"""

from __future__ import annotations

import logging
import socket
import threading
from contextlib import contextmanager
from dataclasses import dataclass

from companion.mavlink import mavutil
from companion.mavlink.mission import Endpoints

log = logging.getLogger(__name__)

RECV_POLL_S = 0.05
"""Longest the reader waits for input before it runs its periodic tasks."""
RECV_CHUNK = 4096
"""Bytes read at a time: about 100 messages, so that senders on a signed link never wait long for its lock."""
RECONNECT_BACKOFF_S = 0.5
"""Pause between reconnection attempts after a connection error."""
CONNECT_TIMEOUT_S = 5.0
"""Longest a reconnection attempt waits for the vehicle's end to answer."""


class LinkError(Exception):
    """A link that cannot be opened, is closed, or a vehicle that did not answer in time."""


@dataclass
class LinkCounters:
    """Counts for the monitor; written by the reader thread, and by senders under the connection's send lock."""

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


class Connection:
    """One pymavlink connection, opened at once; ``closing`` is set when the link begins to close.

    Parameters
    ----------
    connection
        A pymavlink connection string (see `companion.mavlink.link.VehicleLink`).
    endpoints
        The companion's own ids (``own_system``, ``own_component``) are the sender's.
    name
        How errors and logs name the vehicle.
    counters
        Where sends and send errors are counted.
    baud, retries, signing_key
        As `companion.mavlink.link.VehicleLink` takes them, and raises for them
        as it does: `LinkError` for a connection that cannot be opened,
        ``ValueError`` for a key that is not 32 bytes.
    """

    def __init__(
        self, connection: str, endpoints: Endpoints, *, name: str, counters: LinkCounters, baud: int,
        retries: int, signing_key: bytes | None,
    ) -> None:  # fmt: skip
        self.connection = connection
        self.name = name
        self.counters = counters
        self.closing = threading.Event()
        self._send_lock = threading.Lock()  # also keeps the counters exact: several threads send
        self._recv_lock = self._send_lock if signing_key is not None else threading.Lock()
        self._socket = None  # the TCP socket last seen, to notice pymavlink's reconnections
        self._conn = self._open(endpoints, baud, retries, signing_key)

    @contextmanager
    def _exclusive(self):
        """Both locks (one, on a signed link): for replacing or closing the socket."""
        with self._send_lock:
            if self._recv_lock is self._send_lock:
                yield
            else:
                with self._recv_lock:
                    yield

    def _open(self, ep: Endpoints, baud: int, retries: int, signing_key: bytes | None):
        try:
            # no autoreconnect: pymavlink would connect again inside a send or a receive, blocking the
            # thread that happens to be there (the guard's, braking a fish; the reader of several links);
            # `reconnect` does, on the reader loop's thread for it
            conn = mavutil.mavlink_connection(
                self.connection, baud=baud, source_system=ep.own_system, source_component=ep.own_component,
                autoreconnect=False, retries=retries, reconnect_delay=RECONNECT_BACKOFF_S,
            )  # fmt: skip
        except (OSError, ValueError) as exc:
            raise LinkError(f"{self.name}: cannot open {self.connection}: {exc}") from exc
        if signing_key is not None:
            if len(signing_key) != 32:
                conn.close()
                raise ValueError(f"{self.name}: signing key must be 32 bytes, not {len(signing_key)}")
            conn.setup_signing(bytes(signing_key), sign_outgoing=True)
        log.info("%s: opened %s", self.name, self.connection)
        return conn

    # -- receiving (the reader loop's threads) -------------------------------

    def readable_fd(self) -> tuple[int | None, bool]:
        """The file descriptor to wait on (None while a TCP link is disconnected), and whether pymavlink
        opened a new TCP connection since the last call: the server may treat it as a new client."""
        conn = self._conn
        reconnected = False
        if isinstance(conn, mavutil.mavtcp):
            # pymavlink's TCP reconnect opens a new socket but leaves the old fd in conn.fd
            fd = None if conn.port is None else conn.port.fileno()
            if fd is not None and conn.port is not self._socket:
                reconnected = self._socket is not None
                self._socket = conn.port
            conn.fd = fd
        return conn.fd, reconnected

    def recv_msgs(self) -> tuple[list, bool]:
        """The messages that have arrived (none when nothing has), read in one chunk, and whether the
        link has nothing more to read now: a TCP read of less than a chunk emptied the socket (reading
        it again only to be refused was an exception per link and turn on the reader's thread).

        pymavlink's ``recv_msg`` reads a message at a time, the bytes its parser
        needs next: two reads per message and a refused one (an exception)
        when none is left. With 64 links, 30 messages a second each, that was a
        fifth of a companion's interpreter. The same parser, version switch and
        bookkeeping (``post_message``) as ``recv_msg``, on up to `RECV_CHUNK`
        bytes at a time.

        A TCP link that the vehicle drops is left disconnected (`reconnect`
        connects it again): pymavlink would connect again inside ``recv``,
        and a connection attempt to a host that does not answer blocks for
        seconds, which must not hold up the thread that reads other links too.
        """
        with self._recv_lock:
            conn = self._conn
            conn.pre_message()
            if isinstance(conn, mavutil.mavtcp):
                port, data, error = self._recv_tcp(conn)
                drained = len(data) < RECV_CHUNK
            else:
                port, data, error = None, conn.recv(RECV_CHUNK), None
                drained = not data
            if error is None:
                if data and conn.first_byte:
                    conn.auto_mavlink_version(data)
                msgs = conn.mav.parse_buffer(data) or []
                for msg in msgs:
                    conn.post_message(msg)
                return msgs, drained
        # the socket is closed with both locks, after this one is let go: senders take them in that order
        with self._exclusive():
            if conn.port is port:
                port.close()
                conn.port = None
        raise error

    @staticmethod
    def _recv_tcp(conn) -> tuple:
        """(the socket read, the bytes read, the error that ends the connection or None)."""
        port = conn.port
        if port is None:
            return None, b"", None
        try:
            data = port.recv(RECV_CHUNK)
        except (BlockingIOError, InterruptedError):
            return port, b"", None
        except OSError as exc:
            return port, b"", exc
        if not data:
            return port, b"", ConnectionResetError(f"{conn.address}: connection closed by the vehicle")
        return port, data, None

    @property
    def disconnected(self) -> bool:
        """Whether this is a TCP link without a connection (`reconnect` is due)."""
        return isinstance(self._conn, mavutil.mavtcp) and self._conn.port is None

    def reconnect(self) -> None:
        """Try once to connect a disconnected TCP link again; raise ``OSError`` if that fails.

        Connects outside the link's lock (what pymavlink's own reconnection
        does not): the reader loop's turn sends the link's heartbeat, and a
        send must not wait for a connection attempt of up to
        `CONNECT_TIMEOUT_S`.
        """
        if not self.disconnected or self.closing.is_set():
            return
        sock = socket.create_connection(self._conn.destination_addr, timeout=CONNECT_TIMEOUT_S)
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        with self._exclusive():
            if self.closing.is_set() or not self.disconnected:
                sock.close()
            else:
                self._conn.port = sock

    # -- sending ------------------------------------------------------------

    def send(self, msg) -> None:
        """Send one message; raise `LinkError` if the link is closed.

        A socket error is counted, not raised: the message is as good as lost on
        the wire, and every protocol here resends on its own timeouts.
        """
        if self.closing.is_set():
            raise LinkError(f"{self.name}: link is closed")
        with self._send_lock:
            try:
                self._conn.mav.send(msg)
                self.counters.sent += 1
            except OSError as exc:
                self.counters.io_errors += 1
                log.debug("%s: sending %s failed: %s", self.name, msg.get_type(), exc)

    def send_all(self, msgs) -> None:
        for msg in msgs:
            self.send(msg)

    def send_quietly(self, msg) -> None:
        """`send` for the reader thread, which stops on its own when the link closes."""
        try:
            self.send(msg)
        except LinkError:
            pass

    # -- closing ------------------------------------------------------------

    def close(self) -> None:
        """Close the pymavlink connection, once the reader has stopped.

        Also safe when the vehicle went away first: pymavlink's TCP connection
        then holds no socket (``port`` None) and its own ``close`` would raise.
        """
        with self._exclusive():
            if isinstance(self._conn, mavutil.mavtcp) and self._conn.port is None:
                log.debug("%s: closed (the vehicle had already dropped the connection)", self.name)
            else:
                try:
                    self._conn.close()
                except OSError as exc:
                    log.debug("%s: closing %s: %s", self.name, self.connection, exc)
