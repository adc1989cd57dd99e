"""The Zenoh side of shoal: key space, payload schemas, the plan value, session setup, and the bus.

Key space::

    shoal/<fleet>/fish/<id>/plan        latest plan (JSON, also served by a queryable)
    shoal/<fleet>/fish/<id>/pose        position, ~2 Hz
    shoal/<fleet>/fish/<id>/obstacles   newly seen cells
    shoal/<fleet>/fish/<id>/status      state changes
    shoal/<fleet>/fish/<id>/alive       liveliness token

Every payload there is UTF-8 JSON, encoding application/json, with a ``schema`` field; ``cplan`` and
``cpose`` beside them are binary (`companion.compact`). The builders and validators below are the one
definition of each JSON schema: writers, readers and tests all use them. Readers ignore unknown fields.
Inside the companion a plan is a `Plan` value; `Plan.payload` and `Plan.from_payload` are its only
conversions to and from the wire.

Zenoh callbacks run on Zenoh's threads and must not block or call the API (zenoh-python docs), so the
bus only parses and enqueues there (pausing only to give way to planning in a flood, `companion.pacing`);
the daemon drains `Bus.inbox` on its own thread.
"""

from __future__ import annotations

import json
import logging
import math
import queue
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import zenoh

from companion.grid import Cell, GridSpec, path_length
from companion.pacing import Pacer
from companion.signing import sign, verify
from companion.track import Stop, timed_track

log = logging.getLogger(__name__)

SCHEMA_PLAN = "shoal.plan/1"
SCHEMA_POSE = "shoal.pose/1"
SCHEMA_OBSTACLES = "shoal.obstacles/1"
SCHEMA_STATUS = "shoal.status/1"
TOPICS = {"plan": SCHEMA_PLAN, "pose": SCHEMA_POSE, "obstacles": SCHEMA_OBSTACLES, "status": SCHEMA_STATUS}
PLAN_STATUSES = frozenset({"planned", "no_path", "holding", "reached"})
JSON = "application/json"
QUERY_TIMEOUT_S = 2.0
# What one payload may cost a reader, far above any real one (a 100 x 100 diagonal's plan: ~300 cells, 6 kB)
MAX_PAYLOAD_BYTES, MAX_CELLS = 65_536, 4_096  # cells (and waypoints) in a plan or an obstacles report
MAX_REACT_S = 600.0  # a plan's react_s (fleet seconds) at the most
REJECT_LOG_FIRST, REJECT_LOG_EVERY = 10, 1_000  # rejections logged one by one per topic, then every 1000th


class PayloadError(ValueError):
    """A bus payload that is not valid JSON of its schema; the message names the field."""


def key(fleet: str, fish: int | str, topic: str) -> str:
    """The key of one fish's topic.

    >>> key("demo", 3, "plan")
    'shoal/demo/fish/3/plan'
    """
    return f"shoal/{fleet}/fish/{fish}/{topic}"


def parse_key(k: str) -> tuple[str, int, str] | None:
    """``(fleet, fish, topic)`` of a key in the shoal key space, or None.

    >>> parse_key("shoal/demo/fish/3/plan")
    ('demo', 3, 'plan')
    """
    parts = str(k).split("/")
    if len(parts) != 5 or parts[0] != "shoal" or parts[2] != "fish" or not parts[3].isdigit():
        return None
    return parts[1], int(parts[3]), parts[4]


# ---- Schemas -------------------------------------------------------------------


def _need(d: dict, name: str, kinds, schema: str):
    if name not in d:
        raise PayloadError(f"{schema}: missing field {name!r}")
    v = d[name]
    if isinstance(v, bool) and bool not in (kinds if isinstance(kinds, tuple) else (kinds,)):
        raise PayloadError(f"{schema}: field {name!r} has the wrong type ({v!r})")
    if not isinstance(v, kinds):
        raise PayloadError(f"{schema}: field {name!r} has the wrong type ({type(v).__name__})")
    if isinstance(v, float) and not math.isfinite(v):
        raise PayloadError(f"{schema}: field {name!r} is not finite ({v!r})")
    return v


def _cells(v, name: str, schema: str) -> list[tuple[int, int]]:
    if isinstance(v, list) and len(v) > MAX_CELLS:
        raise PayloadError(f"{schema}: field {name!r} has {len(v)} cells, over {MAX_CELLS}")
    if not isinstance(v, list) or not all(
        isinstance(c, list) and len(c) == 2 and all(isinstance(x, int) and not isinstance(x, bool) for x in c)
        for c in v
    ):
        raise PayloadError(f"{schema}: field {name!r} must be a list of [row, col] integer pairs")
    return [(c[0], c[1]) for c in v]


def decode(payload: bytes, schema: str) -> dict:
    """Parse JSON and check the common fields of a schema (``schema``, ``fleet``, ``fish``, ``stamp``)."""
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise PayloadError(f"{schema}: payload of {len(payload)} bytes is over {MAX_PAYLOAD_BYTES}")
    try:
        d = json.loads(bytes(payload).decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise PayloadError(f"{schema}: not UTF-8 JSON ({exc})") from None
    if not isinstance(d, dict):
        raise PayloadError(f"{schema}: payload is not a JSON object")
    if d.get("schema") != schema:
        raise PayloadError(f"expected schema {schema!r}, got {d.get('schema')!r}")
    _need(d, "fleet", str, schema)
    fish = _need(d, "fish", int, schema)
    if not 1 <= fish <= 255:
        raise PayloadError(f"{schema}: fish id {fish} is not in 1..255")
    _need(d, "stamp", (int, float), schema)
    return d


def validate_plan(d: dict) -> dict:
    """Check every required field of a ``shoal.plan/1`` dict; return it."""
    s = SCHEMA_PLAN
    seq = _need(d, "seq", int, s)
    if seq < 0:
        raise PayloadError(f"{s}: seq must be >= 0, got {seq}")
    if _need(d, "status", str, s) not in PLAN_STATUSES:
        raise PayloadError(f"{s}: status must be one of {sorted(PLAN_STATUSES)}, got {d['status']!r}")
    _cells([_need(d, "start", list, s)], "start", s)
    _cells([_need(d, "goal", list, s)], "goal", s)
    cells = _cells(_need(d, "cells", list, s), "cells", s)
    times = _need(d, "times", list, s)
    if len(times) != len(cells) or not all(
        isinstance(t, (int, float)) and not isinstance(t, bool) and math.isfinite(t) for t in times
    ):
        raise PayloadError(f"{s}: times must be {len(cells)} finite numbers, one per cell")
    if any(b < a for a, b in zip(times, times[1:])):
        raise PayloadError(f"{s}: times must not decrease")
    if len(_need(d, "waypoints", list, s)) > MAX_CELLS:
        raise PayloadError(f"{s}: field 'waypoints' has over {MAX_CELLS} entries")
    for i, w in enumerate(d["waypoints"]):
        if not isinstance(w, dict) or not all(k in w for k in ("lat", "lon", "depth", "row", "col")):
            raise PayloadError(f"{s}: waypoints[{i}] needs lat, lon, depth, row, col")
    _need(d, "length_m", (int, float), s)
    _need(d, "planner", dict, s)
    replans = d.get("replans", 0)  # optional: the fish's replans so far
    if not isinstance(replans, int) or isinstance(replans, bool):
        raise PayloadError(f"{s}: replans must be an integer, got {replans!r:.60}")
    known = d.get("planned_round")  # optional: the plans (fish id -> seq) this route keeps clear of
    if known is not None and not (isinstance(known, dict) and all(
            isinstance(v, int) and not isinstance(v, bool) for v in known.values())):
        raise PayloadError(f"{s}: planned_round must map fish ids to plan seqs, got {known!r:.60}")
    if "react_s" in d and not 0.0 <= _need(d, "react_s", (int, float), s) <= MAX_REACT_S:  # optional
        raise PayloadError(f"{s}: react_s must be seconds in [0, {MAX_REACT_S:g}], got {d['react_s']!r:.60}")
    return d


MOVING = "planned"  # the one plan status whose fish is under way; the others hold their cells for good


class Waypoint(NamedTuple):
    """A mission waypoint as a plan publishes it: position, depth (m, positive down) and its cell."""

    lat: float
    lon: float
    depth: float
    row: int
    col: int


@dataclass(frozen=True)
class Plan:
    """One fish's published plan: the swept cells it enters and when (fleet clock), and its waypoints.

    The fish occupies ``cells[k]`` from ``times[k]`` to ``times[k + 1]``; the
    last cell from its time on, or until ``until`` for the committed part of a
    plan (`companion.fleet.committed`), widened by ``slack_s`` (a clock that
    disagrees: `companion.clocks`); neither is on the wire. ``planned_round``
    names the plans (fish id as a string -> seq) the route was made round;
    None where that is not known (a mission adopted after a restart);
    ``react_s`` how long the fish needs to change course after it hears a plan
    (`companion.fleet.committed`). A published moving plan's track is
    ``timed_track(stops)`` less its first ``skipped`` cells (`companion.compact`).
    """

    fleet: str
    fish: int
    seq: int
    stamp: float
    status: str
    start: Cell
    goal: Cell
    cells: tuple[Cell, ...]
    times: tuple[float, ...]
    waypoints: tuple[Waypoint, ...] = ()
    length_m: float = 0.0
    planner: dict = field(default_factory=dict)
    replans: int = 0
    planned_round: dict[str, int] | None = None
    until: float | None = None
    stops: tuple[Stop, ...] = ()
    skipped: int = 0
    slack_s: float = 0.0
    react_s: float = 0.0

    @property
    def moving(self) -> bool:
        return self.status == MOVING

    def payload(self) -> dict:
        """The ``shoal.plan/1`` dict of this plan."""
        d = {"schema": SCHEMA_PLAN, "fleet": self.fleet, "fish": self.fish, "seq": self.seq,
             "stamp": self.stamp, "status": self.status, "start": list(self.start), "goal": list(self.goal),
             "cells": [list(c) for c in self.cells], "times": list(self.times),
             "waypoints": [w._asdict() for w in self.waypoints], "length_m": self.length_m,
             "planner": dict(self.planner), "replans": self.replans, "react_s": self.react_s}
        if self.planned_round is not None:
            d["planned_round"] = dict(self.planned_round)
        return d

    @classmethod
    def from_payload(cls, d: dict) -> Plan:
        """The plan of a validated ``shoal.plan/1`` dict (`validate_plan`); unknown fields are dropped."""
        return cls(
            fleet=d["fleet"], fish=d["fish"], seq=d["seq"], stamp=float(d["stamp"]), status=d["status"],
            start=tuple(d["start"]), goal=tuple(d["goal"]), cells=tuple(tuple(c) for c in d["cells"]),
            times=tuple(float(t) for t in d["times"]),
            waypoints=tuple(Waypoint(w["lat"], w["lon"], w["depth"], w["row"], w["col"]) for w in d["waypoints"]),
            length_m=float(d["length_m"]), planner=dict(d["planner"]), replans=d.get("replans", 0),
            planned_round=None if d.get("planned_round") is None else dict(d["planned_round"]),
            react_s=float(d.get("react_s", 0.0)))


def waypoint(spec: GridSpec, cell: Cell) -> Waypoint:
    """The published waypoint at a cell's centre, at the grid's depth."""
    lat, lon = spec.cell_latlon(cell)
    return Waypoint(lat, lon, spec.depth_m, cell[0], cell[1])


def route_plan(fleet: str, fish: int, seq: int, stamp: float, result, goal: Cell, spec: GridSpec,
               stops: tuple[Stop, ...], replans: int, planned_round: dict[str, int] | None) -> Plan:
    """A moving plan from a `companion.planner.PlanResult` and the stops the fish swims through."""
    cells, times = timed_track(list(stops))
    r = result
    return Plan(
        fleet=fleet, fish=fish, seq=seq, stamp=stamp, status=MOVING, start=tuple(r.cells[0]), goal=goal,
        cells=tuple(cells), times=tuple(times), waypoints=tuple(waypoint(spec, c) for c in r.waypoints),
        length_m=path_length(r.waypoints) * spec.cell_m,
        planner={"algorithm": r.params.get("algorithm", "aco"), "ants": r.params.get("ants"),
                 "iterations": r.params.get("iterations"), "best_iteration": r.best_iteration,
                 "rho_final": r.rho_final, "elapsed_s": r.elapsed_s},
        replans=replans, planned_round=planned_round, stops=tuple(stops))


def still_plan(fleet: str, fish: int, seq: int, stamp: float, status: str, cell: Cell, held: set[Cell],
               goal: Cell, spec: GridSpec, replans: int) -> Plan:
    """A plan of a fish that is not moving (``no_path``, ``reached``): ``cell`` last, ``held`` before it,
    all from ``stamp`` on, for good."""
    cells = sorted(held - {cell}) + [cell]
    return Plan(fleet=fleet, fish=fish, seq=seq, stamp=stamp, status=status, start=cell, goal=goal,
                cells=tuple(cells), times=(stamp,) * len(cells), waypoints=(waypoint(spec, cell),),
                replans=replans)


def pose_payload(fleet: str, fish: int, stamp: float, position, heading_deg: float | None, cell: Cell,
                 state: str, lost: bool, armed: bool, mode: int | None) -> dict:
    """A ``shoal.pose/1`` dict from the vehicle's GLOBAL_POSITION_INT (``position``) and the agent's state."""
    return {"schema": SCHEMA_POSE, "fleet": fleet, "fish": fish, "stamp": stamp,
            "lat": position.lat, "lon": position.lon, "depth": position.depth_m, "heading": heading_deg,
            "vn": position.vn_mps, "ve": position.ve_mps, "row": cell[0], "col": cell[1], "state": state,
            "link": "lost" if lost else "ok", "armed": armed, "mode": mode}


def obstacles_payload(fleet: str, fish: int, stamp: float, blocked, cleared) -> dict:
    """A ``shoal.obstacles/1`` dict: cells newly found blocked and cells found free again."""
    return {"schema": SCHEMA_OBSTACLES, "fleet": fleet, "fish": fish, "stamp": stamp,
            "cells": sorted(map(list, blocked)), "cleared": sorted(map(list, cleared))}


def status_payload(fleet: str, fish: int, stamp: float, state: str, detail: str, replans: int,
                   sonar_rejected: int, sonar_skipped: int, link: dict, clock=None, bus_rejected=None) -> dict:
    """A ``shoal.status/1`` dict: the agent's state, why, its counters, its clock (`companion.clocks`)."""
    return {"schema": SCHEMA_STATUS, "fleet": fleet, "fish": fish, "stamp": stamp, "state": state,
            "detail": detail, "replans": replans, "sonar_rejected": sonar_rejected,
            "sonar_skipped": sonar_skipped, "link": link, "clock": clock, "bus_rejected": bus_rejected or {}}


def validate_obstacles(d: dict) -> dict:
    """Check ``cells`` (and the optional ``cleared``) of a ``shoal.obstacles/1`` dict."""
    _cells(_need(d, "cells", list, SCHEMA_OBSTACLES), "cells", SCHEMA_OBSTACLES)
    _cells(d.get("cleared", []), "cleared", SCHEMA_OBSTACLES)
    return d


def validate_pose(d: dict) -> dict:
    """Check the position fields of a ``shoal.pose/1`` dict (readers use row/col, lat/lon, and vn/ve where
    there: a pose without them is a fish standing still to the guard, `companion.agent.guard`)."""
    s, number = SCHEMA_POSE, (int, float)
    for name, kinds in (("row", int), ("col", int), ("lat", number), ("lon", number), ("vn", number), ("ve", number)):
        if name in d or name not in ("vn", "ve"):
            _need(d, name, kinds, s)
    if not (-90.0 <= d["lat"] <= 90.0 and -180.0 <= d["lon"] <= 180.0):
        raise PayloadError(f"{s}: lat/lon {d['lat']}/{d['lon']} off the globe")
    return d


VALIDATORS = {"plan": validate_plan, "obstacles": validate_obstacles, "pose": validate_pose}


def encode(d: dict) -> bytes:
    return json.dumps(d, separators=(",", ":"), allow_nan=False).encode("utf-8")


# ---- Session -----------------------------------------------------------------


def zenoh_config(mode: str = "peer", listen=(), connect=(), config_file: Path | None = None,
                 wait_for_router: bool = False) -> zenoh.Config:
    """One Config: the JSON5 file if given, then mode and endpoints; multicast scouting off.

    Loopback and explicit endpoints by default, so nothing leaks onto a ship's LAN. ``wait_for_router``:
    in client mode, opening the session waits (retrying with Zenoh's backoff, 1 s growing to 4 s) until
    one of the ``connect`` endpoints answers, where Zenoh's own default gives up at once: a daemon on a
    vehicle whose router is not up yet must wait for it, not exit.
    """
    conf = zenoh.Config.from_file(str(config_file)) if config_file else zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if wait_for_router and mode == "client":
        conf.insert_json5("connect/timeout_ms", "-1")
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


@dataclass
class Message:
    """A parsed bus message waiting in the inbox."""

    topic: str  # plan, pose, obstacles, status, alive
    fish: int
    data: dict | None  # None for liveliness DELETE (the fish left)


class Bus:
    """One Zenoh session for a companion process (or a monitor): publish, subscribe, serve plans.

    With a ``fleet_key``, published plans carry an HMAC tag and received plans
    without a valid tag are rejected.
    """

    served = ("plan",)  # the plan topics this bus publishes, and answers queries on
    queried = ("plan",)  # the plan topics a late joiner's query asks

    def __init__(self, session: zenoh.Session, fleet: str, fleet_key: bytes | None = None):
        self.session = session
        self.fleet = fleet
        self.fleet_key = fleet_key
        self.inbox: queue.Queue[Message] = queue.Queue()
        self.pacer = Pacer()  # the companion's, shared with its fish, where it plans (`companion.pacing`)
        self.rejected: dict[str, int] = {}
        self._lock = threading.Lock()
        self._latest: dict[tuple[int, str], tuple[bytes, str]] = {}  # (fish, topic) -> payload, encoding
        self._tokens: dict[int, object] = {}
        self._queryables: dict[tuple[int, str], object] = {}
        self._publishers: dict[tuple[int, str], object] = {}
        base = f"shoal/{fleet}/fish"
        self._subs = [
            # not this session's own publications: its companion hands its fish's to their siblings
            # (`companion.daemon.Companion.tell_siblings`); with 64 fish in one process, parsing them
            # back took two fifths of the interpreter's time
            session.declare_subscriber(f"{base}/*/*", self._on_sample, allowed_origin=zenoh.Locality.REMOTE),
            session.liveliness().declare_subscriber(f"{base}/*/alive", self._on_alive, history=True),
        ]

    # ---- outgoing ----------------------------------------------------------

    def announce(self, fish: int) -> None:
        """Declare fish's liveliness token and its plan queryable."""
        self._tokens[fish] = self.session.liveliness().declare_token(key(self.fleet, fish, "alive"))
        for topic in self.served:
            k = key(self.fleet, fish, topic)
            self._queryables[(fish, topic)] = self.session.declare_queryable(
                k, lambda q, k=k, f=fish, t=topic: self._on_query(q, k, (f, t)))

    def withdraw(self, fish: int) -> None:
        for obj in [self._tokens.pop(fish, None)] + [self._queryables.pop(k) for k in list(self._queryables)
                                                      if k[0] == fish]:
            if obj is not None:
                obj.undeclare()

    def publish(self, topic: str, d: dict) -> None:
        """Publish a payload dict (its ``fish`` names the key); plans are signed and kept for queries."""
        if topic == "plan" and self.fleet_key:
            sign(d, self.fleet_key)
        self._put(d["fish"], topic, encode(d), JSON)

    def publish_plan(self, plan: Plan, repeat: int = 0) -> None:
        """A plan (``repeat``: 0, or how often it was published before)."""
        self.publish("plan", plan.payload())

    def _put(self, fish: int, topic: str, payload: bytes, encoding: str) -> None:
        if plan := topic in self.served:
            with self._lock:
                self._latest[(fish, topic)] = payload, encoding
        pub = self._publishers.get((fish, topic))
        if pub is None:
            # nothing repeats a plan: it must not be dropped for a full queue (poses are, and come again)
            blocking = {"congestion_control": zenoh.CongestionControl.BLOCK} if plan else {}
            pub = self.session.declare_publisher(key(self.fleet, fish, topic), encoding=encoding, **blocking)
            self._publishers[(fish, topic)] = pub
        pub.put(payload)

    def query_plans(self, timeout_s: float = QUERY_TIMEOUT_S) -> list[dict]:
        """The latest plan of every fish that serves one (a late joiner's view of the fleet)."""
        out = []
        for topic in self.queried:
            for reply in self.session.get(f"shoal/{self.fleet}/fish/*/{topic}", timeout=timeout_s):
                msg = None if reply.ok is None else self._parse(str(reply.ok.key_expr), reply.ok.payload.to_bytes())
                if msg is not None and msg.topic == "plan":
                    out.append(msg.data)
        return out

    def ask_plan(self, fish: int, timeout_s: float = QUERY_TIMEOUT_S) -> None:
        """Ask for one fish's latest plan (it joined, or its link came back): it arrives in the inbox."""
        for topic in self.queried:
            self.session.get(key(self.fleet, fish, topic), self._on_reply, timeout=timeout_s)

    # ---- incoming (Zenoh threads: parse, enqueue, give way to planning) ------

    def _on_query(self, query, k: str, latest: tuple[int, str]) -> None:
        with self._lock:
            payload = self._latest.get(latest)
        if payload is not None:
            query.reply(k, payload[0], encoding=payload[1])

    def _on_reply(self, reply) -> None:
        if reply.ok is not None:
            self._on_sample(reply.ok)

    def _on_sample(self, sample) -> None:
        with self.pacer.reading():  # gives way to planning (`companion.pacing`)
            msg = None if sample.kind != zenoh.SampleKind.PUT else self._parse(str(sample.key_expr),
                                                                               sample.payload.to_bytes())
            if msg is not None:
                self.inbox.put(msg)

    def _on_alive(self, sample) -> None:
        parsed = parse_key(str(sample.key_expr))
        if parsed is not None:
            self.inbox.put(Message("alive", parsed[1], {"alive": sample.kind == zenoh.SampleKind.PUT}))

    def _parse(self, k: str, payload: bytes) -> Message | None:
        parsed = parse_key(k)
        if parsed is None or parsed[2] not in TOPICS:
            return None
        fleet, fish, topic = parsed
        try:
            d = decode(payload, TOPICS[topic])
            if d["fleet"] != self.fleet or fleet != self.fleet:
                raise PayloadError(f"fleet {d['fleet']!r} is not {self.fleet!r}")
            if d["fish"] != fish:
                raise PayloadError(f"fish {d['fish']} published on the key of fish {fish}")
            if topic in VALIDATORS:
                VALIDATORS[topic](d)
            if topic == "plan" and self.fleet_key and not verify(d, self.fleet_key):
                raise PayloadError("plan has no valid HMAC tag for the fleet key")
        except PayloadError as exc:
            self.reject(topic, f"{k}: {exc}")
            return None
        return Message(topic, fish, d)

    def reject(self, topic: str, why: str) -> None:
        """Count a payload of ``topic`` that is not used and say why (not every time: a flood of log lines)."""
        with self._lock:
            n = self.rejected[topic] = self.rejected.get(topic, 0) + 1
        if n <= REJECT_LOG_FIRST:
            log.warning("bus: rejected %s", why)
        elif n % REJECT_LOG_EVERY == 0:
            log.warning("bus: %d %s payloads rejected so far; the latest: %s", n, topic, why)

    def close(self) -> None:
        for fish in list(self._tokens):
            self.withdraw(fish)
        for s in self._subs:
            s.undeclare()
        for p in self._publishers.values():
            p.undeclare()
