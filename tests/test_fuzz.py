"""Bad MAVLink input, to the emulator and to the companion's link.

One seeded corpus of `FRAMES` frames mixes random bytes, truncated and
bit-flipped valid frames, and valid frames with nonsense fields (NaN floats,
latitudes beyond 90 degrees, OBSTACLE_DISTANCE with zero increments or only 0 /
UINT16_MAX distances, foreign system ids, MISSION_COUNT beyond any mission,
COMMAND_LONG with unknown commands or NaN parameters). What a robust pymavlink
parser decodes from the same bytes is the reference each target is held to.
"""

from __future__ import annotations

import collections
import math
import random
import socket
import threading
import time
from dataclasses import dataclass

import numpy as np
import pytest
from mavfakes import GRID10, FakeVehicle, Ground, until
from mavfakes import grid10_mission as mission
from procs import ROOT, Proc, free_port_base, python_module

from companion.fleetview import rejected_count
from companion.grid import GridSpec
from companion.mavlink import MODE_MANUAL, mavlink
from companion.mavlink.link import VehicleLink
from companion.mavlink.mission import waypoint_items
from companion.world import BadScan, Scan, WorldView

FRAMES = 100_000
SEED = 7
OPEN10 = ROOT / "config/scenarios/open10.toml"
HOME = (33.8103, -118.3939)
INT32_MAX, INT32_MIN, UINT16_MAX = 2**31 - 1, -(2**31), 65535
NAN, INF = float("nan"), float("inf")
KNOWN_COMMANDS = (  # what the emulator implements; fuzzed only with non-finite parameters
    mavlink.MAV_CMD_COMPONENT_ARM_DISARM, mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_CMD_MISSION_START,
    mavlink.MAV_CMD_DO_SET_MISSION_CURRENT, mavlink.MAV_CMD_DO_CHANGE_SPEED, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
    mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, mavlink.MAV_CMD_REQUEST_MESSAGE,
    mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, mavlink.MAV_CMD_GET_HOME_POSITION,
)  # fmt: skip
UNKNOWN_COMMAND_BASE = 40_000  # MAV_CMD ids 40000..40999 are unassigned in ardupilotmega
FOREIGN_SYSIDS = (2, 42, 99, 200)  # neither the fish (1) nor the ground stations (255)


# --------------------------------------------------------------------------
# The corpus
# --------------------------------------------------------------------------


def _weird_float(rng: random.Random) -> float:
    return rng.choice((NAN, INF, -INF, 1e38, -1e38, 0.0))


def _nonsense(rng: random.Random):
    """One valid (CRC-correct) message with nonsense in it."""
    kind = rng.randrange(11)
    wf = lambda: _weird_float(rng)  # noqa: E731
    if kind == 0:
        lat = rng.choice((INT32_MAX, INT32_MIN, 91 * 10**7, -91 * 10**7, rng.randint(INT32_MIN, INT32_MAX)))
        lon = rng.choice((INT32_MAX, INT32_MIN, 181 * 10**7, -181 * 10**7, rng.randint(INT32_MIN, INT32_MAX)))
        return mavlink.MAVLink_global_position_int_message(rng.randrange(2**32), lat, lon, INT32_MAX, INT32_MIN,
                                                           -32768, 32767, 0, rng.choice((65535, 36000, 0)))
    if kind == 1:
        return mavlink.MAVLink_mission_item_int_message(
            1, 1, rng.choice((0, 1, 65535, rng.randrange(65536))), rng.randrange(256), rng.randrange(65536), 0, 1,
            wf(), wf(), wf(), wf(), rng.choice((INT32_MAX, INT32_MIN, 91 * 10**7)),
            rng.choice((INT32_MAX, INT32_MIN, 181 * 10**7)), wf(), 0,
        )  # fmt: skip
    if kind == 2:
        d = rng.choice(([0] * 72, [UINT16_MAX] * 72, [rng.randrange(65536) for _ in range(72)]))
        increment, increment_f = rng.choice(((0, 0.0), (0, NAN), (5, -1.0), (0, INF), (255, 0.0), (5, 5.0)))
        lo, hi = rng.choice(((0, 0), (20, 10), (0, 65535), (20, 1000), (65535, 65535)))
        return mavlink.MAVLink_obstacle_distance_message(0, 0, d, increment, lo, hi, increment_f,
                                                         rng.choice((NAN, INF, -720.0, 0.0, -10.0)), 12)
    if kind == 3:
        return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_SUBMARINE, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                                 0xFF, rng.randrange(2**32), 4, 3)
    if kind == 4:
        return mavlink.MAVLink_mission_count_message(1, 1, rng.choice((701, 30000, 65535)), 0)
    if kind == 5:
        p = [wf() for _ in range(7)]
        return mavlink.MAVLink_command_long_message(1, 1, UNKNOWN_COMMAND_BASE + rng.randrange(1000), 0, *p)
    if kind == 6:
        p = [NAN] * 7 if rng.random() < 0.5 else [rng.choice((NAN, INF, -INF, 1e38)) for _ in range(7)]
        return mavlink.MAVLink_command_long_message(1, 1, rng.choice(KNOWN_COMMANDS), 0, *p)
    if kind == 7:
        return mavlink.MAVLink_attitude_message(0, wf(), wf(), wf(), wf(), wf(), wf())
    if kind == 8:
        return mavlink.MAVLink_local_position_ned_message(0, wf(), wf(), wf(), wf(), wf(), wf())
    if kind == 9:
        return mavlink.MAVLink_home_position_message(rng.choice((INT32_MAX, 91 * 10**7)), INT32_MIN, 0, wf(), wf(),
                                                     wf(), [wf()] * 4, wf(), wf(), wf())
    return mavlink.MAVLink_param_set_message(1, 1, b"SPEED_MPS", wf(), 9)


@dataclass
class Corpus:
    data: bytes
    frames: int
    by_kind: collections.Counter  # how the frames were made
    decoded: list  # what a fresh robust parser decodes from ``data``
    bad_data: int  # BAD_DATA items that parser reports


def make_corpus(frames: int = FRAMES, seed: int = SEED) -> Corpus:
    """``frames`` frames of hostile input, seeded; each frame is one item of ``by_kind``."""
    rng = random.Random(seed)
    encoders = {}

    def pack(msg, sysid: int) -> bytes:
        enc = encoders.get(sysid)
        if enc is None:
            enc = encoders[sysid] = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
        return msg.pack(enc)

    chunks, by_kind = [], collections.Counter()
    for _ in range(frames):
        sysid = rng.choice(FOREIGN_SYSIDS) if rng.random() < 0.25 else 1
        r = rng.random()
        if r < 0.15:
            blob = bytearray(rng.randbytes(rng.randint(1, 300)))
            for _ in range(rng.randint(0, 3)):  # false start markers
                blob[rng.randrange(len(blob))] = rng.choice((0xFD, 0xFE))
            chunks.append(bytes(blob))
            by_kind["random_bytes"] += 1
            continue
        frame = pack(_nonsense(rng), sysid)
        if r < 0.30:
            chunks.append(frame[: rng.randrange(1, len(frame))])
            by_kind["truncated"] += 1
        elif r < 0.45:
            flipped = bytearray(frame)
            bit = rng.randrange(8, 8 * len(frame))  # not the start marker: a CRC catches every single-bit error
            flipped[bit // 8] ^= 1 << (bit % 8)
            chunks.append(bytes(flipped))
            by_kind["bit_flipped"] += 1
        else:
            chunks.append(frame)
            by_kind["nonsense_fields" if sysid == 1 else "foreign_system"] += 1
    data = b"".join(chunks)
    return Corpus(data, frames, by_kind, *reference_parse(data))


@pytest.fixture(scope="module")
def corpus() -> Corpus:
    return make_corpus()


def test_the_corpus_is_seeded_and_has_every_kind(corpus):
    assert sum(corpus.by_kind.values()) == FRAMES >= 100_000
    assert set(corpus.by_kind) == {"random_bytes", "truncated", "bit_flipped", "nonsense_fields", "foreign_system"}
    assert make_corpus(200).data == make_corpus(200).data
    kinds = collections.Counter(m.get_type() for m in corpus.decoded)
    for kind in ("GLOBAL_POSITION_INT", "MISSION_ITEM_INT", "OBSTACLE_DISTANCE", "MISSION_COUNT", "COMMAND_LONG"):
        assert kinds[kind] > 1000, kinds
    print(f"\ncorpus: {FRAMES} frames, {len(corpus.data)} bytes, {dict(corpus.by_kind)}; "
          f"reference parser: {len(corpus.decoded)} messages, {corpus.bad_data} BAD_DATA")


# --------------------------------------------------------------------------
# (a) the emulator
# --------------------------------------------------------------------------



class Drain(threading.Thread):
    """Reads (and parses) everything the emulator sends to the fuzzing client, so its output never backs up."""

    def __init__(self, sock: socket.socket):
        super().__init__(daemon=True)
        self.sock = sock
        self.parser = mavlink.MAVLink(None)
        self.parser.robust_parsing = True
        self.acks: collections.Counter = collections.Counter()  # (message, result) -> count

    def run(self) -> None:
        while True:
            try:
                data = self.sock.recv(65536)
            except OSError:
                return
            if not data:
                return
            for m in self.parser.parse_buffer(data) or []:
                if m.get_type() == "COMMAND_ACK":
                    self.acks[("COMMAND_ACK", m.result)] += 1
                elif m.get_type() == "MISSION_ACK":
                    self.acks[("MISSION_ACK", m.type)] += 1


@pytest.mark.slow
def test_emulator_survives_the_corpus_and_still_serves_missions(corpus):
    base = free_port_base(1)
    with Proc(python_module("sitl", "--scenario", str(OPEN10), "--base-port", str(base), "--speedup", "5"),
              name="sitl") as proc:  # fmt: skip
        proc.wait_for("shoal-sitl ready", timeout_s=30)
        g = Ground(base)
        try:
            before = mission([(2, 2), (2, 7), (7, 7)])
            g.upload(before)
            fuzzer = socket.create_connection(("127.0.0.1", base))
            drain = Drain(fuzzer)
            drain.start()
            t0 = time.monotonic()
            for i in range(0, len(corpus.data), 1 << 16):
                fuzzer.sendall(corpus.data[i : i + (1 << 16)])
            sent_s = time.monotonic() - t0
            # the emulator answers every unknown COMMAND_LONG and every oversized MISSION_COUNT it decoded
            unknown = sum(1 for m in corpus.decoded if m.get_type() == "COMMAND_LONG"
                          and m.command >= UNKNOWN_COMMAND_BASE and m.target_system in (0, 1))  # fmt: skip
            huge = sum(1 for m in corpus.decoded if m.get_type() == "MISSION_COUNT")
            until(lambda: drain.acks[("COMMAND_ACK", mavlink.MAV_RESULT_UNSUPPORTED)] >= unknown, timeout_s=60,
                  what=f"{unknown} COMMAND_ACK UNSUPPORTED")  # fmt: skip
            until(lambda: drain.acks[("MISSION_ACK", mavlink.MAV_MISSION_NO_SPACE)] >= huge, timeout_s=30,
                  what=f"{huge} MISSION_ACK NO_SPACE")  # fmt: skip
            handled_s = time.monotonic() - t0
            # NaN in the parameters a command reads is DENIED; only the two requests that read none are accepted
            requests = sum(1 for m in corpus.decoded if m.get_type() == "COMMAND_LONG" and m.command in (
                mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, mavlink.MAV_CMD_GET_HOME_POSITION))  # fmt: skip
            assert drain.acks[("COMMAND_ACK", mavlink.MAV_RESULT_ACCEPTED)] <= requests  # home: FAILED before the EKF
            denied = drain.acks[("COMMAND_ACK", mavlink.MAV_RESULT_DENIED)]
            assert denied > 0
            fuzzer.close()
            # alive, disarmed, in its mode, the old mission untouched, a new mission goes up and comes back
            hb = g.recv("HEARTBEAT")
            assert (hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED, hb.custom_mode) == (0, MODE_MANUAL)
            held = g.download()
            assert len(held) == len(before) and all(a.matches(b) for a, b in zip(before[1:], held[1:]))
            after = mission([(8, 1), (1, 8), (5, 5), (8, 8)])
            g.upload(after)
            held = g.download()
            assert len(held) == len(after) and all(a.matches(b) for a, b in zip(after[1:], held[1:]))
            line = proc.wait_for("client 2 disconnected", timeout_s=10)
        finally:
            g.conn.close()
        assert proc.popen.poll() is None, "the emulator died"
    assert "handler_errors" not in line or " 0 handler errors" in line, line
    assert "Traceback" not in proc.output()
    print(f"\nemulator: {FRAMES} frames ({len(corpus.data)} bytes) written in {sent_s:.1f} s, answered within "
          f"{handled_s:.1f} s; {unknown} unknown commands -> UNSUPPORTED, {denied} NaN parameters -> DENIED, "
          f"{huge} oversized counts -> NO_SPACE; "
          f"log: {line.split('disconnected')[-1].strip()}")


# --------------------------------------------------------------------------
# (b) the companion's link
# --------------------------------------------------------------------------


class FuzzingVehicle:
    """A TCP server that streams the corpus to one client, with valid telemetry from sysid 1 in between."""

    def __init__(self, data: bytes, chunk: int = 8192):
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.port = self.listener.getsockname()[1]
        self.data, self.chunk = data, chunk
        self.enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.done = threading.Event()
        self.valid_sent = 0
        self.sent = bytearray()  # the corpus part of the stream, as sent
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def telemetry(self, t: float) -> bytes:
        lat = round(HOME[0] * 1e7) - int(t * 10)
        msgs = [
            mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_SUBMARINE, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                              mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MODE_MANUAL, 4, 3),
            mavlink.MAVLink_global_position_int_message(int(t * 1000), lat, round(HOME[1] * 1e7), 0, -2000,
                                                        0, 0, 0, 9000),
            mavlink.MAVLink_system_time_message(int((1_700_000_000 + t) * 1e6), int(t * 1000)),
            mavlink.MAVLink_home_position_message(round(HOME[0] * 1e7), round(HOME[1] * 1e7), 0, 0, 0, 0,
                                                  [1, 0, 0, 0], 0, 0, 0),
        ]  # fmt: skip
        self.valid_sent += len(msgs)
        return b"".join(m.pack(self.enc) for m in msgs)

    def _run(self) -> None:
        self.listener.settimeout(10)
        try:
            sock, _ = self.listener.accept()
        except OSError:
            return
        threading.Thread(target=self._drain, args=(sock,), daemon=True).start()
        t0 = time.monotonic()
        try:
            for i in range(0, len(self.data), self.chunk):
                # after garbage, a bogus header may swallow up to 280 bytes: pad so the telemetry survives
                out = self.data[i : i + self.chunk] + bytes(280) + self.telemetry(time.monotonic() - t0)
                sock.sendall(out)
                self.sent += out
            self.done.set()
            while not self._stop.wait(0.05):
                sock.sendall(self.telemetry(time.monotonic() - t0))
        except OSError:
            pass
        finally:
            self.done.set()
            sock.close()

    @staticmethod
    def _drain(sock) -> None:
        try:
            while sock.recv(65536):
                pass
        except OSError:
            pass

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self.listener.close()


def reference_parse(data: bytes) -> tuple[list, int]:
    """What a fresh robust pymavlink parser decodes from ``data``: (messages, BAD_DATA count)."""
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    decoded, bad = [], 0
    for i in range(0, len(data), 65536):
        for m in parser.parse_buffer(data[i : i + 65536]) or []:
            if m.get_type() == "BAD_DATA":
                bad += 1
            else:
                decoded.append(m)
    return decoded, bad


def _finite_position(pos) -> bool:
    return pos is not None and all(math.isfinite(v) for v in (pos.lat, pos.lon, pos.depth_m)) and (
        -90 <= pos.lat <= 90 and -180 <= pos.lon <= 180)  # fmt: skip


def test_link_survives_the_corpus_counts_rejections_and_keeps_a_sane_state(corpus):
    fake = FuzzingVehicle(corpus.data)
    try:
        with VehicleLink(f"tcp:127.0.0.1:{fake.port}", sysid=1) as lk:
            assert fake.done.wait(120), "the corpus was not sent"
            decoded, bad = reference_parse(bytes(fake.sent))
            foreign = sum(1 for m in decoded if m.get_srcSystem() != 1)
            ours = [m for m in decoded if m.get_srcSystem() == 1]
            insane = sum(1 for m in ours if m.get_type() in ("GLOBAL_POSITION_INT", "ATTITUDE", "LOCAL_POSITION_NED",
                                                              "HOME_POSITION"))  # fmt: skip
            # pymavlink's connection reads a few bytes at a time and resynchronises differently from the
            # reference parser, so the counts are compared by order of magnitude, not exactly
            until(lambda: lk.stats()["foreign_system"] >= foreign // 2, timeout_s=60, what="foreign messages")
            # the reader may still be behind the sender on a loaded machine: the counts are read once it
            # has read as far as the reference parser's garbage goes
            until(lambda: lk.stats()["bad_data"] >= bad, timeout_s=60, what=f"{bad} BAD_DATA counted")
            lk.wait_position(5.0)
            s = lk.state
            stats = lk.stats()
            assert stats["handler_errors"] == 0
            assert foreign // 2 <= stats["foreign_system"] <= foreign
            # every position, attitude, local position and home in the corpus is nonsense (off the globe or
            # non-finite), except the few whose random values happen to be sane: those are the upper bound
            assert 0 < stats["bad_values"] <= insane
            # the monitor's rejected column counts exactly these: a fuzzed link shows them all
            rejected = rejected_count({"link": stats})
            assert rejected == stats["bad_data"] + stats["foreign_system"] + stats["bad_values"] >= bad + foreign // 2
            assert _finite_position(s.position) and abs(s.position.lat - HOME[0]) < 0.01
            assert s.home is not None and (s.home.lat, s.home.lon) == HOME
            assert s.heading_deg is None or math.isfinite(s.heading_deg)
            assert s.local is None or all(math.isfinite(v) for v in (s.local.north_m, s.local.east_m, s.local.down_m))
            # a fuzzed HEARTBEAT from sysid 1 is indistinguishable from a real one; the next real one wins
            until(lambda: lk.state.custom_mode == MODE_MANUAL, what="the real heartbeat's mode")
            assert math.isfinite(lk.fleet_time())
    finally:
        fake.close()
    print(f"\nlink: {FRAMES} frames + {fake.valid_sent} valid messages; stats {stats}")


@pytest.mark.slow
def test_after_the_corpus_a_link_uploads_to_the_real_emulator(corpus):
    """The same process that was fed the corpus then works with the emulator (no global parser state damaged)."""
    fake = FuzzingVehicle(corpus.data[: len(corpus.data) // 10])
    try:
        with VehicleLink(f"tcp:127.0.0.1:{fake.port}", sysid=1) as lk:
            assert fake.done.wait(60)
            until(lambda: lk.stats()["bad_data"] > 0, what="garbage counted")
    finally:
        fake.close()
    base = free_port_base(1)
    with Proc(python_module("sitl", "--scenario", str(OPEN10), "--base-port", str(base)), name="sitl") as proc:
        proc.wait_for("shoal-sitl ready", timeout_s=30)
        with VehicleLink(f"tcp:127.0.0.1:{base}", sysid=1) as lk:
            home = lk.wait_position(30.0).home
            items = waypoint_items([GRID10.cell_latlon(c) for c in [(2, 2), (5, 5), (8, 2)]], (home.lat, home.lon), 2.0)
            assert lk.check_upload(lk.upload_mission(items, timeout_s=10.0)).ok
            held = lk.download_mission(timeout_s=10.0)
            assert len(held) == 4 and all(a.matches(b) for a, b in zip(items[1:], held[1:]))


# --------------------------------------------------------------------------
# The sonar decoder and the world model
# --------------------------------------------------------------------------


def test_fuzzed_obstacle_distance_decodes_or_raises_badscan_and_never_corrupts_the_map(corpus):
    readings = [m for m in corpus.decoded if m.get_type() == "OBSTACLE_DISTANCE"]
    spec = GridSpec(rows=20, cols=20, cell_m=1.0, origin_lat=HOME[0], origin_lon=HOME[1])
    view = WorldView(spec)
    rng = np.random.default_rng(SEED)
    bad, integrated, cells_changed = 0, 0, 0
    for m in readings:
        inc = m.increment_f if m.increment_f > 0 else float(m.increment)  # as ObstacleReading does
        heading = float(rng.choice([0.0, 90.0, 359.9, math.nan]))
        try:
            scan = Scan.decode(m.distances, inc, m.angle_offset, m.min_distance, m.max_distance, heading)
        except BadScan:
            bad += 1
            continue
        assert all(math.isfinite(b) for b in scan.bearings_deg)
        assert all(r is None or 0 < r <= scan.max_range_m for r in scan.ranges_m)
        if integrated < 100:  # integrating is the slow part (beams of up to 655 m walk off the grid)
            change = view.integrate(scan, -10.5, 10.5, now=float(integrated))
            integrated += 1
            cells_changed += len(change.blocked) + len(change.cleared)
            assert all(spec.contains(c) for c in change.blocked | change.cleared)
    assert np.isfinite(view.logodds).all() and view.logodds.shape == spec.shape
    assert view.blocked.shape == spec.shape and view.blocked.dtype == bool
    assert bad > 0 and integrated == 100
    print(f"\nsonar: {len(readings)} fuzzed OBSTACLE_DISTANCE, {bad} BadScan, {integrated} integrated "
          f"({cells_changed} cell changes, map finite)")


# --------------------------------------------------------------------------
# Closing a link whose vehicle went away first
# --------------------------------------------------------------------------


def test_close_after_the_vehicle_went_away_does_not_raise():
    fake = FakeVehicle()
    lk = VehicleLink(fake.connection, sysid=1, connect_retries=0)
    try:
        lk.wait_heartbeat(5.0)
    finally:
        fake.close()  # listener and client gone: pymavlink's reconnection fails and leaves no socket
    until(lambda: lk._conn._conn.port is None, timeout_s=10.0, what="pymavlink without a socket")
    lk.close()
    lk.close()  # idempotent
