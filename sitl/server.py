"""The emulator process: one single-threaded loop serving every fish over TCP.

Fish ``i`` listens on ``127.0.0.1:(base_port + 10*(i-1))`` (ArduPilot SITL's
convention) and takes any number of clients. Each client's byte stream has its
own pymavlink parser (robust parsing: garbage is skipped without harming the
other clients) and its own encoder (its own sequence numbers). Telemetry and
STATUSTEXT go to every client of the fish; COMMAND_ACK, PARAM_VALUE lists and
the mission protocol go to the client that asked (a mission transaction has one
partner; ArduPilot does the same per channel).

Time: the physics advances in fixed sim steps (``physics_hz``); sim time is
paced against the wall clock at ``--speedup`` (1 = real time). If the machine
cannot keep up, sim time slows down rather than skipping steps.

Signing: a fish with a key signs everything it sends, and refuses
unsigned (or wrongly signed) commands, mode changes, parameter writes and
mission uploads; other unsigned messages (heartbeats, requests for telemetry,
downloads) are still read.

Bad input: each client counts what it sent (messages, bad data, unknown
message ids, refused signatures, messages whose handling failed); the counts
are logged when the client goes (a WARNING if anything was rejected), and the
first refused signature of a client is logged at once.

Link faults (``[link]``): each message, in either direction and to each client,
is dropped with probability ``loss`` (seeded per fish); ``latency_ms`` delays
both directions (wall clock); a fish inside a ``silent`` window (sim time) sends
nothing and ignores what it receives.
"""

from __future__ import annotations

import collections
import itertools
import json
import logging
import random
import selectors
import socket
import time
from dataclasses import dataclass, field
from pathlib import Path

from companion.mavlink import AUTOPILOT_COMPONENT, fish_tcp_port, mavlink
from sitl import sonar
from sitl.commands import handle_message
from sitl.scenario import LinkConfig, Scenario
from sitl.vehicle import Vehicle
from sitl.world import TruthLog, World

log = logging.getLogger(__name__)

RECV_BYTES = 65536
MAX_OUTBUF_BYTES = 4 * 1024 * 1024  # a client this far behind is disconnected
MAX_CATCHUP_STEPS = 50  # physics steps per loop turn before sim time gives way to the wall clock
SIGNING_EPOCH_S = 1420070400  # MAVLink 2 signing timestamps count 10 us from 2015-01-01
UNSIGNED_REFUSED = frozenset({
    mavlink.MAVLINK_MSG_ID_COMMAND_LONG, mavlink.MAVLINK_MSG_ID_COMMAND_INT, mavlink.MAVLINK_MSG_ID_SET_MODE,
    mavlink.MAVLINK_MSG_ID_PARAM_SET, mavlink.MAVLINK_MSG_ID_MISSION_COUNT, mavlink.MAVLINK_MSG_ID_MISSION_ITEM,
    mavlink.MAVLINK_MSG_ID_MISSION_ITEM_INT, mavlink.MAVLINK_MSG_ID_MISSION_CLEAR_ALL,
    mavlink.MAVLINK_MSG_ID_MISSION_SET_CURRENT, mavlink.MAVLINK_MSG_ID_MISSION_WRITE_PARTIAL_LIST,
})


class LinkFaults:
    """Loss, latency and silence for one fish's links; randomness from a seeded RNG.

    >>> f = LinkFaults(LinkConfig(loss=0.5, seed=1), fish_id=1)
    >>> sum(f.drop() for _ in range(1000)) in range(450, 551)
    True
    """

    def __init__(self, cfg: LinkConfig, fish_id: int):
        self.cfg = cfg
        self.fish_id = fish_id
        self.delay_s = cfg.latency_ms / 1000.0
        self.rng = random.Random(cfg.seed * 1000 + fish_id)

    def drop(self) -> bool:
        return self.cfg.loss > 0 and self.rng.random() < self.cfg.loss

    def silent(self, t_s: float) -> bool:
        return self.cfg.silent_at(self.fish_id, t_s)


class _Sink:
    """A file-like target for a pymavlink encoder: appends to a client's output buffer."""

    def __init__(self, buf: bytearray):
        self.buf = buf

    def write(self, data: bytes) -> None:
        self.buf.extend(data)


@dataclass(eq=False)
class Client:
    """One TCP client of one fish: its parser, its encoder and its pending output."""

    id: int
    sock: socket.socket
    fish_id: int
    signing_key: bytes | None = None
    outbuf: bytearray = field(default_factory=bytearray)

    def __post_init__(self):
        self.counts: collections.Counter = collections.Counter()
        self.parser = mavlink.MAVLink(None)
        self.parser.robust_parsing = True
        self.encoder = mavlink.MAVLink(_Sink(self.outbuf), srcSystem=self.fish_id, srcComponent=AUTOPILOT_COMPONENT)
        if self.signing_key is not None:
            self._setup_signing(self.signing_key)

    def _setup_signing(self, key: bytes) -> None:
        self.parser.signing.secret_key = key
        self.parser.signing.allow_unsigned_callback = lambda mav, msg_id: msg_id not in UNSIGNED_REFUSED
        self.encoder.signing.secret_key = key
        self.encoder.signing.sign_outgoing = True
        self.encoder.signing.link_id = self.id % 256
        self.encoder.signing.timestamp = int((time.time() - SIGNING_EPOCH_S) * 100_000)

    def parse(self, data: bytes) -> list:
        """The valid messages in ``data``; bad bytes and refused signatures are skipped and counted."""
        good = []
        for m in self.parser.parse_buffer(data) or []:
            kind = m.get_type()
            if kind == "BAD_DATA":
                refused = m.reason == "Invalid signature"
                self.counts["refused_signature" if refused else "bad_data"] += 1
                if refused and self.counts["refused_signature"] == 1:
                    log.warning("fish %d: client %d: refused an unsigned or wrongly signed message (id %d)",
                                self.fish_id, self.id, _msg_id(m.data))
            elif kind.startswith("UNKNOWN"):
                self.counts["unknown_id"] += 1
            else:
                self.counts["messages"] += 1
                good.append(m)
        return good

    def report(self) -> str:
        """The counts for the log: ``123 messages, 4 bad data, ...``."""
        names = ("messages", "bad_data", "unknown_id", "refused_signature", "handler_errors")
        return ", ".join(f"{self.counts[n]} {n.replace('_', ' ')}" for n in names)

    @property
    def rejected(self) -> int:
        return sum(self.counts[n] for n in ("bad_data", "unknown_id", "refused_signature", "handler_errors"))


def _msg_id(frame) -> int:
    """The message id in a raw MAVLink 2 frame (-1 if too short to tell)."""
    return frame[7] | frame[8] << 8 | frame[9] << 16 if len(frame) >= 10 and frame[0] == 0xFD else -1


class FishPort:
    """One fish's listening socket, clients and fault-injecting message queues."""

    def __init__(self, vehicle: Vehicle, port: int, faults: LinkFaults):
        self.vehicle = vehicle
        self.port = port
        self.faults = faults
        self.clients: dict[int, Client] = {}
        self.inbound: collections.deque = collections.deque()  # (release_wall_s, client_id, msg)
        self.outbound: collections.deque = collections.deque()  # (release_wall_s, Reply)
        self.listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self.listener.bind(("127.0.0.1", port))
            self.listener.listen(8)
        except OSError as exc:
            self.listener.close()
            raise OSError(exc.errno, f"fish {vehicle.id}: cannot listen on 127.0.0.1:{port}: {exc.strerror}") from None
        self.listener.setblocking(False)

    def receive(self, client: Client, data: bytes, sim_t: float, now: float) -> None:
        """Queue what a client sent, minus what the faults drop."""
        for msg in client.parse(data):
            if self.faults.silent(sim_t) or self.faults.drop():
                continue
            self.inbound.append((now + self.faults.delay_s, client.id, msg))

    def deliver(self, now: float) -> None:
        """Hand the vehicle every inbound message whose latency has passed."""
        while self.inbound and self.inbound[0][0] <= now:
            _, client_id, msg = self.inbound.popleft()
            try:
                handle_message(self.vehicle, client_id, msg, now)
            except Exception:  # noqa: BLE001 - one bad message must not end every fish's emulation; logged
                client = self.clients.get(client_id)
                if client is not None:
                    client.counts["handler_errors"] += 1
                log.exception("fish %d: error handling %s from client %d", self.vehicle.id, msg.get_type(), client_id)

    def collect(self, sim_t: float, now: float) -> None:
        """Move the vehicle's outbox into the delayed outbound queue (nothing while silent)."""
        replies = self.vehicle.drain()
        if self.faults.silent(sim_t):
            return
        self.outbound.extend((now + self.faults.delay_s, r) for r in replies)

    def transmit(self, now: float) -> None:
        """Encode every due outbound message for its client(s), each copy subject to loss."""
        while self.outbound and self.outbound[0][0] <= now:
            _, reply = self.outbound.popleft()
            targets = self.clients.values() if reply.link is None else [self.clients.get(reply.link)]
            for client in targets:
                if client is not None and not self.faults.drop():
                    client.encoder.send(reply.msg)


class Server:
    """The whole fleet: a `World`, one `FishPort` per fish, and the loop that paces them."""

    def __init__(self, scenario: Scenario, speedup: float = 1.0, base_port: int = 5760,
                 log_path: Path | None = None, summary_path: Path | None = None, mcap_path: Path | None = None):
        self.scenario = scenario
        self.speedup = speedup
        self.summary_path = summary_path
        self.world = World(scenario, unix_start_s=time.time())
        self.dt = 1.0 / scenario.sim.physics_hz
        mcap = None
        if mcap_path is not None:  # the Foxglove SDK is loaded only when asked for
            from sitl.recording import McapTruth

            mcap = McapTruth(mcap_path, self.world.unix_start_s, self.world.vehicles)
        self.truth = TruthLog(log_path, scenario.sim.log_hz, mcap)
        self.selector = selectors.DefaultSelector()
        self.ports: list[FishPort] = []
        self.stopping = False
        self._ids = itertools.count(1)
        self._base_port = base_port

    def open(self) -> str:
        """Bind every fish's port; return the readiness line ``shoal-sitl ready fish=1:5760,...``."""
        try:
            for fid, vehicle in self.world.vehicles.items():
                faults = LinkFaults(self.scenario.link, fid)
                port = FishPort(vehicle, fish_tcp_port(fid, self._base_port), faults)
                self.ports.append(port)
                self.selector.register(port.listener, selectors.EVENT_READ, (port, None))
        except OSError:
            self.summary_path = None  # nothing ran: no summary
            self.close()
            raise
        sonar.warm_up()
        return "shoal-sitl ready fish=" + ",".join(f"{p.vehicle.id}:{p.port}" for p in self.ports)

    def run(self) -> None:
        """Serve until `stopping` is set (by a signal handler); the summary is written on the way out."""
        wall0 = time.monotonic()
        self.truth.record(self.world)  # the state at t = 0
        try:
            while not self.stopping:
                wall0 = self._advance(wall0)
                timeout = wall0 + (self.world.t_s + self.dt) / self.speedup - time.monotonic()
                self._serve(max(0.0, timeout))
        finally:
            self.close()

    def _advance(self, wall0: float) -> float:
        """Run the physics steps that are due by the wall clock; return the (possibly re-anchored) start."""
        now = time.monotonic()
        target = (now - wall0) * self.speedup
        steps = 0
        while self.world.t_s + self.dt <= target + 1e-9:
            self.world.step(self.dt)
            self.truth.record(self.world)
            steps += 1
            if steps >= MAX_CATCHUP_STEPS:
                return now - self.world.t_s / self.speedup
        return wall0

    def _serve(self, timeout: float) -> None:
        """Wait for socket events up to ``timeout``, then move messages in and out."""
        for key, mask in self.selector.select(timeout):
            port, client = key.data
            if client is None:
                self._accept(port)
            else:
                if mask & selectors.EVENT_READ:
                    self._read(port, client)
                if mask & selectors.EVENT_WRITE:
                    self._write(port, client)
        now = time.monotonic()
        for port in self.ports:
            port.deliver(now)
            port.vehicle.outbox.extend(port.vehicle.mission.poll(now) + port.vehicle.fence.poll(now))
            port.collect(self.world.t_s, now)
            port.transmit(now)
            for client in list(port.clients.values()):
                if client.outbuf:
                    self._write(port, client)

    def _accept(self, port: FishPort) -> None:
        try:
            sock, addr = port.listener.accept()
        except BlockingIOError:
            return
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        client = Client(next(self._ids), sock, port.vehicle.id, port.vehicle.cfg.signing_key)
        port.clients[client.id] = client
        self.selector.register(sock, selectors.EVENT_READ, (port, client))
        log.info("fish %d: client %d connected from %s:%d", port.vehicle.id, client.id, *addr)

    def _read(self, port: FishPort, client: Client) -> None:
        try:
            data = client.sock.recv(RECV_BYTES)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            log.info("fish %d: client %d: %s", port.vehicle.id, client.id, exc)
            data = b""
        if not data:
            self._drop_client(port, client, "disconnected")
            return
        port.receive(client, data, self.world.t_s, time.monotonic())

    def _write(self, port: FishPort, client: Client) -> None:
        if client.id not in port.clients:
            return
        try:
            sent = client.sock.send(client.outbuf)
        except (BlockingIOError, InterruptedError):
            sent = 0
        except OSError as exc:
            self._drop_client(port, client, str(exc))
            return
        del client.outbuf[:sent]
        if len(client.outbuf) > MAX_OUTBUF_BYTES:
            self._drop_client(port, client, "not reading (output buffer full)")
            return
        events = selectors.EVENT_READ | (selectors.EVENT_WRITE if client.outbuf else 0)
        self.selector.modify(client.sock, events, (port, client))

    def _drop_client(self, port: FishPort, client: Client, why: str) -> None:
        level = logging.WARNING if client.rejected else logging.INFO
        log.log(level, "fish %d: client %d %s (%s)", port.vehicle.id, client.id, why, client.report())
        port.clients.pop(client.id, None)
        self.selector.unregister(client.sock)
        client.sock.close()

    def close(self) -> None:
        """Close every socket, the log, and write the summary."""
        for port in self.ports:
            for client in list(port.clients.values()):
                self._drop_client(port, client, "closed at exit")
            self.selector.unregister(port.listener)
            port.listener.close()
        self.ports.clear()
        self.truth.close()
        if self.summary_path is not None:
            self.summary_path.write_text(json.dumps(self.world.summary()) + "\n", encoding="utf-8")
            self.summary_path = None

