"""The compact binary form of plans and poses, for thin links (acoustic modems: frames of 32 to 256 bytes).

A moving plan travels as the stops its track is swept from, not as the
track: every receiver rebuilds the cells and times with the sender's own
code, `companion.track.timed_track`, so both forms of a plan agree exactly.
For that the sender publishes only quantized plans (`quantize`): the stamp
and every stop time a whole number of milliseconds of the fleet clock
(``ms / 1000``), the point where the fish set off to 1/`ORIGIN_STEPS` of a
cell, the other stops cell centres. A still plan (``no_path``, ``reached``)
carries its few held cells. Keys, beside the JSON ones::

    shoal/<fleet>/fish/<id>/cplan   the compact plan (also served by a queryable)
    shoal/<fleet>/fish/<id>/cpose   the compact pose

Layout: unsigned integers are LEB128 varints (``u``), signed ones zigzag
varints (``s``), cells ``u row, u col`` or deltas ``s drow, s dcol`` from
the cell before::

    plan:  0x11, flags, fish byte, u seq, u stamp_ms, u replans, start, goal,
           stops body | cells body, [planned_round], [u react_s in 0.1 s], [tag: 16 bytes]
      flags: bits 0-1 status (planned, no_path, holding, reached); 2 stops body;
             3 the stops pass through the first waypoint; 4 planned_round; 5 tag; 6 react_s
      stops body:  u n_waypoints, first waypoint, deltas; the origin as
                   s, s in 1/1024 cell from the first waypoint's centre; the
                   first stop's arrival s ms from the stamp, then per stop
                   s (departure - arrival) ms and s (next arrival - departure) ms;
                   u cells skipped (cells the fish had swept when it was re-timed)
      cells body:  u n, first cell, deltas, per cell s ms from the time before
                   (the first from the stamp)
      planned_round: u (2 n + b), u first fish id, then b = 0: u (gap - 1) per
                   further id, or b = 1: u bytes, a bitmap of the further ids
                   (bit i: first id + 1 + i); per id s (its seq - this plan's seq)
      tag:         HMAC-SHA256 under the fleet key of the fleet name, a zero
                   byte and everything before the tag, first 16 bytes
    pose:  0x24, u stamp_ms, s (lat - the grid's origin lat) * 1e7,
           s (lon - the grid's origin lon) * 1e7, s depth cm,
           u heading in 0.1 degree + 1 (0: none), s row, s col,
           s velocity north cm/s, s velocity east cm/s,
           flags (bits 0-2 state, 3 link lost, 4 armed, 5 mode), [u mode];
           0x23: the same without the velocity (a pose that has none)
      lat and lon are MAVLink's 1e-7 degree, from the grid's north-west corner (itself rounded to
      1e-7 degree): 2 bytes each on a grid of up to about 80 m, where the whole value takes 5

The compact plan does not carry the planner's diagnostics (``planner`` is
empty) and the receiver computes the waypoints' positions and ``length_m``
from the fleet's grid, as the sender did.
"""

from __future__ import annotations

import dataclasses
import hashlib
import hmac
import logging

from companion import bus
from companion.bus import MOVING, SCHEMA_POSE, PayloadError, Plan, validate_pose, waypoint
from companion.grid import Cell, GridSpec, centre, path_length
from companion.track import Stop, timed_track

PLAN_FORMAT, POSE_FORMAT = 0x11, 0x24  # the first byte of each
POSE_FORMAT_STILL = 0x23  # a pose without its velocity
STATUSES = ("planned", "no_path", "holding", "reached")
POSE_STATES = ("connecting", "waiting_position", "running", "holding", "reached", "lost")
ORIGIN_STEPS = 1024  # the origin to 1/1024 cell: 1 mm on a 1 m grid, and exact in binary floating point
TAG_BYTES = 16
TOPICS = {"cplan": "plan", "cpose": "pose"}  # compact topic -> the JSON topic of the same payload
ENCODING = "application/octet-stream"
_STOPS, _VIA_FIRST, _ROUND, _TAG, _REACT = 4, 8, 16, 32, 64
_MAX_VARINT_BYTES = 10

log = logging.getLogger(__name__)


class CompactError(PayloadError):
    """A compact payload that cannot be decoded; the message says what was wrong."""


# --------------------------------------------------------------------------
# Quantized plans: what a sender publishes, so that both forms agree
# --------------------------------------------------------------------------


def to_ms(t_s: float) -> int:
    """Fleet-clock seconds to whole milliseconds.

    >>> to_ms(1700000000.0004), to_ms(1700000000.0006)
    (1700000000000, 1700000000001)
    """
    return round(t_s * 1000.0)


def quantized_stamp(t_s: float) -> float:
    """A plan's stamp: the fleet clock on the millisecond."""
    return _at(to_ms(t_s), 0)


def quantize(stamp_s: float, stops: list[Stop]) -> tuple[float, tuple[Stop, ...]]:
    """The stamp and stops a published plan is built from: times on the millisecond, the first point
    (where the fish sets off) to 1/`ORIGIN_STEPS` of a cell; the others are cell centres already.

    >>> quantize(10.00049, [((1.2345, 0.5), 10.0016, 10.0016), ((0.5, 3.5), 12.5, 13.0)])
    (10.0, (((1.234375, 0.5), 10.002, 10.002), ((0.5, 3.5), 12.5, 13.0)))
    """
    stamp_ms = to_ms(stamp_s)
    out = []
    for i, (p, arr, dep) in enumerate(stops):
        if i == 0:
            p = (round(p[0] * ORIGIN_STEPS) / ORIGIN_STEPS, round(p[1] * ORIGIN_STEPS) / ORIGIN_STEPS)
        out.append((p, _at(stamp_ms, to_ms(arr) - stamp_ms), _at(stamp_ms, to_ms(dep) - stamp_ms)))
    return stamp_ms / 1000.0, tuple(out)


def _at(stamp_ms: int, offset_ms: int) -> float:
    """The one way a time is rebuilt from the stamp and an offset, by the sender and every receiver."""
    return (stamp_ms + offset_ms) / 1000.0


def swept(stops: tuple[Stop, ...], skipped: int) -> tuple[tuple[Cell, ...], tuple[float, ...]]:
    """The cells and times of a plan swept along ``stops``, less the first ``skipped`` cells."""
    cells, times = timed_track(list(stops))
    return tuple(cells[skipped:]), tuple(times[skipped:])


def retimed(plan: Plan, seq: int, stamp_s: float, lag_s: float, skip: int) -> Plan:
    """A moving plan ``lag_s`` later (earlier when negative) from ``stamp_s``, without the first ``skip``
    cells of its published track (the fish has swept them)."""
    stamp, stops = quantize(stamp_s, [(p, arr + lag_s, dep + lag_s) for p, arr, dep in plan.stops])
    skipped = plan.skipped + skip
    cells, times = swept(stops, skipped)
    return dataclasses.replace(plan, seq=seq, stamp=stamp, cells=cells, times=times, stops=stops, skipped=skipped)


# --------------------------------------------------------------------------
# Varints
# --------------------------------------------------------------------------


class _Writer:
    def __init__(self):
        self.buf = bytearray()

    def u(self, n: int) -> None:
        if n < 0:
            raise ValueError(f"compact: {n} is negative where an unsigned number is due")
        while True:
            low, n = n & 0x7F, n >> 7
            self.buf.append(low | (0x80 if n else 0))
            if not n:
                return

    def s(self, n: int) -> None:
        self.u(2 * n if n >= 0 else -2 * n - 1)

    def cells(self, cells) -> None:
        """The first cell, then deltas."""
        self.u(cells[0][0])
        self.u(cells[0][1])
        for a, b in zip(cells, cells[1:]):
            self.s(b[0] - a[0])
            self.s(b[1] - a[1])


class _Reader:
    def __init__(self, data: bytes, what: str):
        self.data, self.i, self.what = bytes(data), 0, what

    def byte(self) -> int:
        if self.i >= len(self.data):
            raise CompactError(f"{self.what}: truncated at byte {self.i}")
        self.i += 1
        return self.data[self.i - 1]

    def u(self) -> int:
        n = shift = 0
        for _ in range(_MAX_VARINT_BYTES):
            b = self.byte()
            n |= (b & 0x7F) << shift
            shift += 7
            if not b & 0x80:
                return n
        raise CompactError(f"{self.what}: a number at byte {self.i} runs over {_MAX_VARINT_BYTES} bytes")

    def s(self) -> int:
        n = self.u()
        return n >> 1 if not n & 1 else -((n + 1) >> 1)

    def count(self, name: str, most: int) -> int:
        n = self.u()
        if n > most:
            raise CompactError(f"{self.what}: {n} {name}, more than the {most} there can be")
        return n

    def cells(self, n: int, spec: GridSpec, name: str) -> tuple[Cell, ...]:
        out = [(self.u(), self.u())] if n else []
        for _ in range(n - 1):
            out.append((out[-1][0] + self.s(), out[-1][1] + self.s()))
        off = [c for c in out if not spec.contains(c)]
        if off:
            raise CompactError(f"{self.what}: {name} {list(off[0])} is off the {spec.rows} x {spec.cols} grid")
        return tuple(out)

    def end(self) -> None:
        if self.i != len(self.data):
            raise CompactError(f"{self.what}: {len(self.data) - self.i} bytes left over after the payload")


# --------------------------------------------------------------------------
# Plans
# --------------------------------------------------------------------------


def encode_plan(plan: Plan, fleet_key: bytes | None = None) -> bytes:
    """The compact form of a quantized plan (`quantize`); ValueError for one that is not."""
    stamp_ms = to_ms(plan.stamp)
    if _at(stamp_ms, 0) != plan.stamp:
        raise ValueError(f"compact: plan {plan.seq} of fish {plan.fish} has a stamp off the millisecond")
    w = _Writer()
    flags = STATUSES.index(plan.status)
    body = _Writer()
    if plan.moving and plan.stops:
        flags |= _STOPS | (_VIA_FIRST if _stops_body(body, plan, stamp_ms) else 0)
    else:
        _cells_body(body, plan, stamp_ms)
    if plan.planned_round is not None:
        flags |= _ROUND
        _round(body, plan)
    if plan.react_s:
        flags |= _REACT
        body.u(round(plan.react_s * 10))
    flags |= _TAG if fleet_key else 0
    w.buf += bytes((PLAN_FORMAT, flags, plan.fish))
    for n in (plan.seq, stamp_ms, plan.replans, *plan.start, *plan.goal):
        w.u(n)
    data = bytes(w.buf + body.buf)
    return data + _tag(fleet_key, plan.fleet, data) if fleet_key else data


def _stops_body(w: _Writer, plan: Plan, stamp_ms: int) -> bool:
    """Write the stops; whether they pass through the first waypoint's centre."""
    wps = [(p.row, p.col) for p in plan.waypoints]
    points = [p for p, _, _ in plan.stops[1:]]
    via_first = len(wps) == 1 or points == [centre(c) for c in wps]
    if not wps or points != [centre(c) for c in (wps if via_first else wps[1:])]:
        raise ValueError(f"compact: the stops of plan {plan.seq} of fish {plan.fish} are not its waypoints")
    w.u(len(wps))
    w.cells(wps)
    origin = plan.stops[0][0]
    for x, c in zip(origin, wps[0]):
        q = origin_steps(x)
        w.s(q - (c * ORIGIN_STEPS + ORIGIN_STEPS // 2))
    previous = 0
    for _, arr, dep in plan.stops:
        a, d = _offset(arr, stamp_ms, plan), _offset(dep, stamp_ms, plan)
        w.s(a - previous)
        w.s(d - a)
        previous = d
    w.u(plan.skipped)
    return via_first


def origin_steps(x: float) -> int:
    """A quantized origin coordinate in 1/`ORIGIN_STEPS` cell; ValueError if it is not quantized."""
    q = round(x * ORIGIN_STEPS)
    if q / ORIGIN_STEPS != x:
        raise ValueError(f"compact: the origin coordinate {x!r} is not on 1/{ORIGIN_STEPS} of a cell")
    return q


def _offset(t: float, stamp_ms: int, plan: Plan) -> int:
    """Milliseconds of ``t`` after the stamp, exactly as `_at` rebuilds it."""
    off = to_ms(t) - stamp_ms
    if _at(stamp_ms, off) != t:
        raise ValueError(f"compact: plan {plan.seq} of fish {plan.fish} has a time off the millisecond ({t!r})")
    return off


def _cells_body(w: _Writer, plan: Plan, stamp_ms: int) -> None:
    w.u(len(plan.cells))
    if plan.cells:
        w.cells(plan.cells)
    previous = 0
    for t in plan.times:
        off = _offset(t, stamp_ms, plan)
        w.s(off - previous)
        previous = off


def _round(w: _Writer, plan: Plan) -> None:
    """planned_round: the fish ids as gaps or as a bitmap, whichever is shorter (a fish low in a large
    fleet's order names nearly every other fish), then their seqs against this plan's own (small for a
    fleet's plans: every seq starts at its companion's start time in ms and rises by one a plan)."""
    known = sorted((_fish_id(k), v) for k, v in plan.planned_round.items())
    ids = [f for f, _ in known]
    gaps = [b - a - 1 for a, b in zip(ids, ids[1:])]
    bitmap = bytearray((ids[-1] - ids[0] + 7) // 8) if ids else bytearray()
    for f in ids[1:]:
        bitmap[(f - ids[0] - 1) // 8] |= 1 << ((f - ids[0] - 1) % 8)
    as_bitmap = len(bitmap) + 1 < len(gaps)
    w.u(2 * len(ids) + as_bitmap)
    if ids:
        w.u(ids[0])
    if as_bitmap:
        w.u(len(bitmap))
        w.buf += bitmap
    else:
        for g in gaps:
            w.u(g)
    for _, seq in known:
        w.s(seq - plan.seq)


def _fish_id(k: str) -> int:
    if not (isinstance(k, str) and k.isdigit() and 1 <= int(k) <= 255):
        raise ValueError(f"compact: planned_round key {k!r} is not a fish id 1..255")
    return int(k)


def _tag(fleet_key: bytes, fleet: str, data: bytes) -> bytes:
    return hmac.new(fleet_key, fleet.encode("utf-8") + b"\0" + data, hashlib.sha256).digest()[:TAG_BYTES]


def decode_plan(data: bytes, fleet: str, fish: int, spec: GridSpec, fleet_key: bytes | None = None) -> Plan:
    """The plan of a compact payload heard on fish ``fish``'s key of ``fleet``, rebuilt on ``spec``.

    Raises
    ------
    CompactError
        For a payload that is truncated, of another format, off the grid,
        for another fish, or without a valid tag under ``fleet_key``.
    """
    what = f"compact plan of fish {fish}"
    if fleet_key:
        if len(data) <= TAG_BYTES or not hmac.compare_digest(
                _tag(fleet_key, fleet, data[:-TAG_BYTES]), data[-TAG_BYTES:]):
            raise CompactError(f"{what}: no valid tag for the fleet key")
        data = data[:-TAG_BYTES]
    r = _Reader(data, what)
    if r.byte() != PLAN_FORMAT:
        raise CompactError(f"{what}: not a compact plan (format byte {data[0]:#04x})")
    flags, sender = r.byte(), r.byte()
    if sender != fish:
        raise CompactError(f"{what}: it names fish {sender}")
    if bool(flags & _TAG) != bool(fleet_key):
        raise CompactError(f"{what}: {'tagged' if flags & _TAG else 'untagged'}, and the fleet "
                           f"{'has no' if not fleet_key else 'has a'} key")
    seq, stamp_ms, replans = r.u(), r.u(), r.u()
    start, goal = (r.u(), r.u()), (r.u(), r.u())
    stamp, status = _at(stamp_ms, 0), STATUSES[flags & 3]
    stops, skipped = (), 0
    if flags & _STOPS:
        wps, stops, skipped = _read_stops(r, spec, stamp_ms, bool(flags & _VIA_FIRST))
        cells, times = swept(stops, skipped)
    else:
        cells, times = _read_cells(r, spec, stamp_ms)
        wps = cells[-1:] if cells else ()
    planned_round = _read_round(r, seq) if flags & _ROUND else None
    react_s = r.count("tenths of a second to react", round(bus.MAX_REACT_S * 10)) / 10 if flags & _REACT else 0.0
    r.end()
    return Plan(fleet, fish, seq, stamp, status, start, goal, cells, times,
                tuple(waypoint(spec, c) for c in wps),
                path_length(list(wps)) * spec.cell_m if status == MOVING else 0.0, {}, replans, planned_round,
                stops=stops, skipped=skipped, react_s=react_s)


def _read_stops(r: _Reader, spec: GridSpec, stamp_ms: int, via_first: bool):
    wps = r.cells(r.count("waypoints", spec.rows * spec.cols), spec, "waypoint")
    if not wps:
        raise CompactError(f"{r.what}: a moving plan without waypoints")
    origin = tuple((c * ORIGIN_STEPS + ORIGIN_STEPS // 2 + r.s()) / ORIGIN_STEPS for c in wps[0])
    if not all(-1 <= x <= n + 1 for x, n in zip(origin, spec.shape)):
        raise CompactError(f"{r.what}: the origin {origin} is off the grid")
    points = [origin] + [centre(c) for c in (wps if via_first or len(wps) == 1 else wps[1:])]
    stops, previous = [], 0
    for p in points:
        arr = previous + r.s()
        dep = arr + r.s()
        stops.append((p, _at(stamp_ms, arr), _at(stamp_ms, dep)))
        previous = dep
    stops = tuple(stops)
    skipped = r.u()
    if skipped >= len(timed_track(list(stops))[0]):
        raise CompactError(f"{r.what}: {skipped} cells skipped of a shorter track")
    return wps, stops, skipped


def _read_cells(r: _Reader, spec: GridSpec, stamp_ms: int):
    cells = r.cells(r.count("cells", spec.rows * spec.cols), spec, "cell")
    times, at = [], 0
    for _ in cells:
        at += r.s()
        times.append(_at(stamp_ms, at))
    if any(b < a for a, b in zip(times, times[1:])):
        raise CompactError(f"{r.what}: times must not decrease")
    return cells, tuple(times)


def _read_round(r: _Reader, seq: int) -> dict[str, int]:
    head = r.count("planned_round entries", 2 * 255 + 1)
    n, as_bitmap = head // 2, head % 2
    ids = [r.u()] if n else []
    if as_bitmap:
        bitmap = [r.byte() for _ in range(r.count("planned_round bitmap bytes", 32))]
        ids += [ids[0] + 1 + i for i in range(8 * len(bitmap)) if bitmap[i // 8] >> (i % 8) & 1]
    else:
        for _ in range(n - 1):
            ids.append(ids[-1] + r.u() + 1)
    if len(ids) != n or any(not 1 <= f <= 255 for f in ids):
        raise CompactError(f"{r.what}: planned_round names {len(ids)} fish ({ids[:3]}...), not {n} in 1..255")
    return {str(f): seq + r.s() for f in ids}


# --------------------------------------------------------------------------
# Poses
# --------------------------------------------------------------------------


def encode_pose(d: dict, spec: GridSpec) -> bytes:
    """The compact form of a ``shoal.pose/1`` dict (`companion.bus.pose_payload`) on the fleet's grid."""
    w = _Writer()
    with_velocity = "vn" in d
    lat0, lon0 = _origin_e7(spec)
    w.buf.append(POSE_FORMAT if with_velocity else POSE_FORMAT_STILL)
    w.u(to_ms(d["stamp"]))
    w.s(round(d["lat"] * 1e7) - lat0)
    w.s(round(d["lon"] * 1e7) - lon0)
    w.s(round(d["depth"] * 100))
    w.u(0 if d["heading"] is None else round(d["heading"] * 10) % 3600 + 1)
    w.s(d["row"])
    w.s(d["col"])
    if with_velocity:
        w.s(round(d["vn"] * 100))
        w.s(round(d["ve"] * 100))
    flags = (POSE_STATES.index(d["state"]) | (8 if d["link"] == "lost" else 0) | (16 if d["armed"] else 0)
             | (32 if d["mode"] is not None else 0))
    w.buf.append(flags)
    if d["mode"] is not None:
        w.u(d["mode"])
    return bytes(w.buf)


def decode_pose(data: bytes, fleet: str, fish: int, spec: GridSpec) -> dict:
    """The ``shoal.pose/1`` dict of a compact pose heard on fish ``fish``'s key (validated), on the
    fleet's grid ``spec``."""
    r = _Reader(data, f"compact pose of fish {fish}")
    form = r.byte()
    if form not in (POSE_FORMAT, POSE_FORMAT_STILL):
        raise CompactError(f"{r.what}: not a compact pose (format byte {data[0]:#04x})")
    stamp_ms, lat, lon, depth, heading, row, col = r.u(), r.s(), r.s(), r.s(), r.u(), r.s(), r.s()
    velocity = (r.s() / 100.0, r.s() / 100.0) if form == POSE_FORMAT else None
    flags = r.byte()
    if flags & 7 >= len(POSE_STATES):
        raise CompactError(f"{r.what}: state {flags & 7} is not one of 0..{len(POSE_STATES) - 1}")
    mode = r.u() if flags & 32 else None
    r.end()
    lat0, lon0 = _origin_e7(spec)
    d = {"schema": SCHEMA_POSE, "fleet": fleet, "fish": fish, "stamp": stamp_ms / 1000.0,
         "lat": (lat + lat0) / 1e7, "lon": (lon + lon0) / 1e7, "depth": depth / 100.0,
         "heading": None if heading == 0 else (heading - 1) / 10.0,
         "row": row, "col": col, "state": POSE_STATES[flags & 7], "link": "lost" if flags & 8 else "ok",
         "armed": bool(flags & 16), "mode": mode}
    if velocity is not None:
        d["vn"], d["ve"] = velocity
    return validate_pose(d)


def _origin_e7(spec: GridSpec) -> tuple[int, int]:
    """The grid's north-west corner in MAVLink's 1e-7 degree: what a compact pose's position is from."""
    return round(spec.origin_lat * 1e7), round(spec.origin_lon * 1e7)
