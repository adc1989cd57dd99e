"""The compact plan and pose: both forms of a plan agree exactly, sizes, bad input."""

from __future__ import annotations

import dataclasses
import math

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from companion import bus, compact, thinbus
from companion.compact import CompactError
from companion.grid import GridSpec, centre, path_length
from companion.planner import PlanResult
from companion.track import stops as track_stops

SPEC = GridSpec(rows=64, cols=64, cell_m=1.0, origin_lat=33.81, origin_lon=-118.39)
KEY = bytes(range(16))
T0 = 1_760_000_000.0  # fleet clock: UNIX seconds


def moving_plan(waypoints, t0, sec_per_cell=1.25, waits=None, origin=None, via_start=False, fish=3,
                seq=1_760_000_000_123, planned_round=None, spec=SPEC):
    """A plan made as `companion.agent.voyage` makes one: waypoint times, the stops from where the fish
    is, quantized, the published track swept from them."""
    waits = waits or [0.0] * len(waypoints)
    first, last, t = {}, {}, t0
    for i, c in enumerate(waypoints):
        if i:
            t += math.dist(waypoints[i - 1], c) * sec_per_cell
        first[c] = t
        t += waits[i]
        last[c] = t
    swum = track_stops(waypoints, first, last, origin or centre(waypoints[0]), via_start)
    stamp, stops = compact.quantize(t0, swum)
    result = PlanResult("ok", list(waypoints), path_length(waypoints), list(waypoints), path_length(waypoints),
                        3, [], 0.02, 0.1, {"algorithm": "aco", "ants": 20, "iterations": 40})
    return bus.route_plan("demo", fish, seq, stamp, result, waypoints[-1], spec, stops, 4, planned_round)


def by_json(plan: bus.Plan) -> bus.Plan:
    """What a JSON subscriber gets: the bytes on the wire, parsed and validated."""
    return bus.Plan.from_payload(bus.validate_plan(bus.decode(bus.encode(plan.payload()), bus.SCHEMA_PLAN)))


def by_compact(plan: bus.Plan, key=None, spec=SPEC) -> bus.Plan:
    return compact.decode_plan(compact.encode_plan(plan, key), plan.fleet, plan.fish, spec, key)


FIELDS = ("fleet", "fish", "seq", "stamp", "status", "start", "goal", "cells", "times", "waypoints",
          "length_m", "replans", "planned_round", "react_s")


def assert_same(a: bus.Plan, b: bus.Plan) -> None:
    for name in FIELDS:
        assert getattr(a, name) == getattr(b, name), name


# ---- small cases, checked by hand ------------------------------------------


def test_a_three_waypoint_plan_sweeps_the_same_cells_and_times_from_its_stops():
    # fish 3 sets off from (0.5, 0.75) at t0 along row 0 to (0, 4) (4 cells at 1.25 s: there at 5 s),
    # then down to (4, 4); cell (0, c) is entered when the fish passes its centre, c + 0.5
    plan = moving_plan([(0, 0), (0, 4), (4, 4)], T0, origin=(0.5, 0.75))
    back = by_compact(plan)
    assert back.cells == plan.cells == by_json(plan).cells
    assert back.times == plan.times == by_json(plan).times
    assert back.cells == ((0, 0), (0, 1), (0, 2), (0, 3), (0, 4), (1, 4), (2, 4), (3, 4), (4, 4))
    assert [round(t - T0, 4) for t in back.times] == [0.0, 1.0, 2.3333, 3.6667, 5.0, 6.25, 7.5, 8.75, 10.0]
    assert back.stops == plan.stops
    assert back.waypoints == plan.waypoints and back.length_m == 8.0
    assert back.planner == {}  # the planner's diagnostics stay in the JSON form


def test_the_point_where_a_fish_sets_off_is_kept_to_a_1024th_of_a_cell():
    plan = moving_plan([(0, 0), (0, 4)], T0 + 0.0004, origin=(0.9, 0.6))
    assert plan.stops[0] == ((922 / 1024, 614 / 1024), T0, T0)
    assert plan.stamp == T0
    assert by_compact(plan).stops == plan.stops


def test_a_still_plan_carries_its_held_cells_all_from_its_stamp():
    stamp = compact.quantized_stamp(T0 + 0.0004)
    plan = bus.still_plan("demo", 5, 9, stamp, "no_path", (3, 3), {(3, 3), (3, 4), (4, 3)}, (9, 9), SPEC, 2)
    data = compact.encode_plan(plan)
    back = compact.decode_plan(data, "demo", 5, SPEC)
    assert back.cells == ((3, 4), (4, 3), (3, 3)) and back.times == (T0,) * 3
    assert_same(back, by_json(plan))
    # format, flags, fish, seq 9, stamp (6 bytes), replans, start, goal: 15 bytes; 3 cells 7; 3 times 3
    assert len(data) == 25


def test_planned_round_decodes_to_the_same_binding_decision():
    own_seq = 1_760_000_000_500
    plan = moving_plan([(0, 0), (0, 4)], T0, seq=own_seq + 7,
                       planned_round={"1": own_seq, "2": own_seq + 40, "9": own_seq - 3_000_000})
    back = by_compact(plan)
    assert back.planned_round == {"1": own_seq, "2": own_seq + 40, "9": own_seq - 3_000_000}
    assert back.planned_round.get("1") == own_seq and back.planned_round.get("4") is None


def test_a_retimed_plan_keeps_its_stops_and_skips_the_cells_swept():
    plan = moving_plan([(0, 0), (0, 6)], T0)
    later = compact.retimed(plan, plan.seq + 1, T0 + 3.0, lag_s=0.7, skip=2)
    assert later.cells == plan.cells[2:] and later.skipped == 2
    assert later.times == tuple(round(t + 0.7, 3) for t in plan.times[2:])
    again = compact.retimed(later, later.seq + 1, T0 + 4.0, lag_s=-0.2, skip=1)
    assert again.skipped == 3 and again.cells == plan.cells[3:]
    assert_same(by_compact(again), again)
    assert_same(by_json(again), again)


def test_a_signed_plan_needs_the_fleet_key_and_an_intact_tag():
    plan = moving_plan([(0, 0), (0, 4)], T0)
    data = compact.encode_plan(plan, KEY)
    assert_same(compact.decode_plan(data, "demo", 3, SPEC, KEY), plan)
    with pytest.raises(CompactError, match="no valid tag"):
        compact.decode_plan(data[:-1] + bytes([data[-1] ^ 1]), "demo", 3, SPEC, KEY)
    with pytest.raises(CompactError, match="no valid tag"):
        compact.decode_plan(data, "other-fleet", 3, SPEC, KEY)
    with pytest.raises(CompactError, match="no valid tag"):
        compact.decode_plan(compact.encode_plan(plan), "demo", 3, SPEC, KEY)
    with pytest.raises(CompactError, match="tagged, and the fleet has no key"):
        compact.decode_plan(data, "demo", 3, SPEC)


# ---- sizes ----------------------------------------------------------------


def zigzag_waypoints(n: int) -> list:
    """n waypoints zig-zagging across a 64 x 64 grid, 5 rows and 5 columns apart."""
    return [(5 * i, 5 + 40 * (i % 2) + i) for i in range(n)]


@pytest.mark.parametrize("fleet_size", [16, 64])
def test_a_12_waypoint_plan_fits_256_bytes(fleet_size):
    seq = 1_760_000_000_900
    # a fish low in the order plans round every other fish's plan, seqs of the same companion's clock
    known = {str(f): seq - 13 * f for f in range(1, fleet_size)}
    plan = moving_plan(zigzag_waypoints(12), T0, waits=[0.0, 2.5] * 6, origin=(0.7, 5.3), fish=fleet_size,
                       seq=seq, planned_round=known)
    data = compact.encode_plan(plan, KEY)
    assert len(data) <= 256, len(data)
    assert len(bus.encode(bus.sign(plan.payload(), KEY))) > 10 * len(data)
    assert_same(compact.decode_plan(data, "demo", fleet_size, SPEC, KEY), plan)


def test_a_pose_is_about_a_tenth_of_its_json():
    pose = {"schema": bus.SCHEMA_POSE, "fleet": "demo", "fish": 7, "stamp": T0 + 0.25, "lat": 33.8101234,
            "lon": -118.3898765, "depth": 2.0, "heading": 271.4, "row": 12, "col": 40, "state": "running",
            "link": "ok", "armed": True, "mode": 3}
    data = compact.encode_pose(pose, SPEC)
    assert compact.decode_pose(data, "demo", 7, SPEC) == pose
    # format 1, stamp 6, lat 2 and lon 2 (1234 and 1235 in 1e-7 degree from the grid's corner), depth 2,
    # heading 2, row 1, col 1, flags 1, mode 1
    assert len(data) == 19
    assert len(bus.encode(pose)) > 8 * len(data)


def test_a_pose_with_its_velocity_keeps_it_to_the_cm_per_s():
    pose = {"schema": bus.SCHEMA_POSE, "fleet": "demo", "fish": 7, "stamp": T0 + 0.25, "lat": 33.8101234,
            "lon": -118.3898765, "depth": 2.0, "heading": 271.4, "vn": -0.03, "ve": 0.79, "row": 12, "col": 40,
            "state": "running", "link": "ok", "armed": True, "mode": 3}
    data = compact.encode_pose(pose, SPEC)
    assert data[0] == compact.POSE_FORMAT
    assert compact.decode_pose(data, "demo", 7, SPEC) == pose
    assert len(data) == 19 + 1 + 2  # velocity north -3 cm/s (1 byte), east 79 cm/s (2 bytes)


def test_a_pose_without_heading_or_mode_and_a_lost_link():
    pose = {"schema": bus.SCHEMA_POSE, "fleet": "demo", "fish": 2, "stamp": T0, "lat": -0.5, "lon": 179.9,
            "depth": 0.0, "heading": None, "row": -1, "col": 3, "state": "lost", "link": "lost",
            "armed": False, "mode": None}
    assert compact.decode_pose(compact.encode_pose(pose, SPEC), "demo", 2, SPEC) == pose


@given(st.integers(-900_000_000, 900_000_000), st.integers(-1_800_000_000, 1_800_000_000),
       st.floats(-89.0, 89.0), st.floats(-179.0, 179.0), st.booleans())
def test_a_pose_anywhere_decodes_to_exactly_its_json_on_any_grid(lat_e7, lon_e7, lat0, lon0, moving):
    spec = GridSpec(rows=64, cols=64, cell_m=1.0, origin_lat=lat0, origin_lon=lon0)
    pose = {"schema": bus.SCHEMA_POSE, "fleet": "demo", "fish": 9, "stamp": T0 + 0.125, "lat": lat_e7 / 1e7,
            "lon": lon_e7 / 1e7, "depth": 1.5, "heading": 12.3, "row": 3, "col": 4, "state": "running",
            "link": "ok", "armed": True, "mode": 3}
    if moving:
        pose["vn"], pose["ve"] = 0.5, -0.25
    assert compact.decode_pose(compact.encode_pose(pose, spec), "demo", 9, spec) == pose


# ---- bad input ---------------------------------------------------------------


@pytest.mark.parametrize("mangle, why", [
    (lambda d: d[:-3], "truncated"),
    (lambda d: b"\x12" + d[1:], "not a compact plan"),
    (lambda d: d + b"\x00", "left over"),
    (lambda d: d[:2] + b"\x04" + d[3:], "names fish 4"),
    (lambda d: d[:3] + b"\xff" * 11 + d[3:], "runs over 10 bytes"),
])
def test_a_mangled_plan_is_refused_with_what_was_wrong(mangle, why):
    data = compact.encode_plan(moving_plan([(0, 0), (0, 4)], T0))
    with pytest.raises(CompactError, match=why):
        compact.decode_plan(mangle(data), "demo", 3, SPEC)


def test_a_plan_off_the_receivers_grid_is_refused():
    data = compact.encode_plan(moving_plan([(0, 0), (0, 40)], T0))
    with pytest.raises(CompactError, match=r"waypoint \[0, 40\] is off the 10 x 10 grid"):
        compact.decode_plan(data, "demo", 3, GridSpec(10, 10, 1.0, 33.81, -118.39))


def test_only_quantized_plans_are_encoded():
    plan = moving_plan([(0, 0), (0, 4)], T0)
    with pytest.raises(ValueError, match="stamp off the millisecond"):
        compact.encode_plan(bus.Plan(**{**vars(plan), "stamp": T0 + 1e-4}))
    shifted = tuple((p, a + 1e-4, d) for p, a, d in plan.stops)
    with pytest.raises(ValueError, match="time off the millisecond"):
        compact.encode_plan(bus.Plan(**{**vars(plan), "stops": shifted}))


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=80))
def test_random_bytes_decode_or_are_refused(data):
    try:
        plan = compact.decode_plan(b"\x11" + data, "demo", 3, SPEC)
    except CompactError:
        return
    assert all(SPEC.contains((w.row, w.col)) for w in plan.waypoints)


# ---- round trips over generated plans ----------------------------------------


@st.composite
def plans(draw):
    rows, cols = draw(st.integers(2, 64)), draw(st.integers(2, 64))
    spec = GridSpec(rows, cols, draw(st.sampled_from([0.5, 1.0, 2.0])), 33.81, -118.39)
    cell = st.tuples(st.integers(0, rows - 1), st.integers(0, cols - 1))
    wps = draw(st.lists(cell, min_size=1, max_size=14, unique=True))
    t0 = draw(st.floats(1.6e9, 1.9e9))
    waits = draw(st.lists(st.sampled_from([0.0, 0.0, 0.35, 2.0, 7.123]), min_size=len(wps), max_size=len(wps)))
    nudge = st.floats(-0.6, 0.6)
    origin = (wps[0][0] + 0.5 + draw(nudge), wps[0][1] + 0.5 + draw(nudge))
    fish = draw(st.integers(1, 255))
    seq = draw(st.integers(0, 2**45))
    known = draw(st.none() | st.dictionaries(st.integers(1, 255).map(str), st.integers(0, 2**45), max_size=64))
    plan = moving_plan(wps, t0, draw(st.floats(0.3, 4.0)), waits, origin, draw(st.booleans()), fish, seq,
                       known, spec)
    for _ in range(draw(st.integers(0, 2))):  # re-timed on the way
        if len(plan.cells) > 1:
            skip = draw(st.integers(0, len(plan.cells) - 2))
            plan = compact.retimed(plan, plan.seq + 1, plan.stamp + draw(st.floats(0, 30)),
                                   draw(st.floats(-5, 5)), skip)
    if draw(st.booleans()):
        held = set(draw(st.lists(cell, min_size=0, max_size=8)))
        status = draw(st.sampled_from(["no_path", "reached", "holding"]))
        plan = bus.still_plan("demo", fish, seq, compact.quantized_stamp(t0), status, wps[-1], held, wps[-1],
                              spec, 1)
    react = draw(st.sampled_from([0.0, 0.1, 0.3, 2.7, 19.9, bus.MAX_REACT_S]))  # as a fish publishes it
    return dataclasses.replace(plan, react_s=react), spec


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(plans(), st.booleans())
def test_the_compact_form_decodes_to_exactly_the_cells_and_times_of_the_json_form(case, signed):
    plan, spec = case
    key = KEY if signed else None
    from_json, from_compact = by_json(plan), by_compact(plan, key, spec)
    assert_same(from_compact, from_json)
    assert_same(from_json, plan)


# ---- on the bus: two sessions over loopback ------------------------------------


@pytest.fixture
def two_sessions():
    """A listening peer and one connected to it, on an ephemeral loopback port."""
    import zenoh
    from procs import free_port

    at = f"tcp/127.0.0.1:{free_port()}"
    a = zenoh.open(bus.zenoh_config("peer", listen=[at]))
    conf = bus.zenoh_config("peer", connect=[at])
    conf.insert_json5("listen/endpoints", "[]")
    b = zenoh.open(conf)
    yield a, b
    b.close()
    a.close()


def next_message(b: bus.Bus, topic: str, timeout_s: float = 5.0) -> bus.Message:
    import queue
    import time

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            msg = b.inbox.get(timeout=0.1)
        except queue.Empty:
            continue
        if msg.topic == topic:
            return msg
    raise AssertionError(f"no {topic} within {timeout_s} s")


def wait_until(check, timeout_s: float = 5.0):
    import time

    deadline = time.monotonic() + timeout_s
    while not check():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.05)


def wait_for_route(sa, sb) -> None:
    """Until a put on ``sa`` reaches a subscriber declared on ``sb`` now (so also those declared before:
    a put reaches only the subscribers whose declarations its session has)."""
    heard = []
    probe = sb.declare_subscriber("shoal/probe", lambda s: heard.append(1))
    wait_until(lambda: sa.put("shoal/probe", b"") or heard)
    probe.undeclare()


def test_a_compact_writer_is_heard_in_both_forms_and_a_json_reader_in_its_own(two_sessions):
    sa, sb = two_sessions
    writer = thinbus.ThinBus(sa, "demo", SPEC, KEY, write=True)
    both = thinbus.ThinBus(sb, "demo", SPEC, KEY)
    json_only = bus.Bus(sb, "demo", KEY)
    writer.announce(3)
    wait_for_route(sa, sb)  # and the way back: the token and the queryable, declared together
    wait_until(lambda: any(m.topic == "alive" for m in list(both.inbox.queue)))
    plan = moving_plan([(0, 0), (0, 4), (4, 4)], T0, origin=(0.5, 0.75), planned_round={"1": 5})
    writer.publish_plan(plan)
    heard = [next_message(both, "plan").data, next_message(both, "plan").data]
    assert sorted("tag" in d for d in heard) == [False, True]  # the JSON form is signed, the compact one tagged
    for d in heard:
        assert_same(bus.Plan.from_payload(d), plan)
    assert_same(bus.Plan.from_payload(next_message(json_only, "plan").data), plan)
    assert json_only.inbox.empty()  # the compact form is not a JSON reader's business
    # a late joiner asks for it: both forms answer
    assert sorted(len(d["cells"]) for d in both.query_plans(timeout_s=3.0)) == [9, 9]
    both.ask_plan(3)
    assert_same(bus.Plan.from_payload(next_message(both, "plan").data), plan)
    for b in (writer, both, json_only):
        b.close()


def test_a_bad_compact_payload_is_counted_and_the_bus_goes_on(two_sessions):
    sa, sb = two_sessions
    reader = thinbus.ThinBus(sb, "demo", SPEC)
    pose = {"schema": bus.SCHEMA_POSE, "fleet": "demo", "fish": 4, "stamp": T0, "lat": 33.8, "lon": -118.39,
            "depth": 2.0, "heading": 90.0, "row": 1, "col": 2, "state": "running", "link": "ok", "armed": True,
            "mode": 3}
    writer = thinbus.ThinBus(sa, "demo", SPEC, write=True)
    wait_for_route(sa, sb)
    sa.put(bus.key("demo", 4, "cplan"), b"\x11\x00")
    sa.put(bus.key("demo", 4, "cpose"), b"\x23" + b"\xff" * 12)
    writer.publish("pose", pose)
    assert next_message(reader, "pose").data == pose  # the JSON form
    assert next_message(reader, "pose").data == pose  # and the compact one, after the two bad ones
    assert reader.rejected == {"plan": 1, "pose": 1}
    writer.close()
    reader.close()


def test_a_plan_that_is_not_quantized_goes_out_as_json_only(two_sessions, caplog):
    sa, sb = two_sessions
    writer, reader = thinbus.ThinBus(sa, "demo", SPEC, write=True), thinbus.ThinBus(sb, "demo", SPEC)
    wait_for_route(sa, sb)
    plan = moving_plan([(0, 0), (0, 4)], T0)
    off = bus.Plan(**{**vars(plan), "stamp": T0 + 1e-4})
    writer.publish_plan(off)
    assert "stamp off the millisecond" in caplog.text
    writer.publish_plan(plan)  # the next one goes out in both forms
    assert [next_message(reader, "plan").data["stamp"] for _ in range(3)] == [T0 + 1e-4, T0, T0]
    writer.close()
    reader.close()


def test_a_plan_repeats_compact_only_once_after_a_fish_joined_and_as_json_every_time(two_sessions):
    sa, sb = two_sessions
    writer, reader = thinbus.ThinBus(sa, "demo", SPEC, write=True), bus.Bus(sb, "demo")
    counts = {}
    raw = sb.declare_subscriber("shoal/demo/fish/3/*", lambda s: counts.update(
        {str(s.key_expr)[-5:]: counts.get(str(s.key_expr)[-5:], 0) + 1}))
    wait_for_route(sa, sb)
    plan = moving_plan([(0, 0), (0, 4)], T0)
    for repeat in range(4):  # nobody joined: the compact form goes out once
        writer.publish_plan(plan, repeat)
    wait_until(lambda: counts == {"/plan": 4, "cplan": 1})
    reader.announce(5)  # a fish of the other session joins
    assert next_message(writer, "alive").fish == 5
    for repeat in range(4):  # its session may not have had the first put: the first repeat goes out too
        writer.publish_plan(plan, repeat)
    wait_until(lambda: counts == {"/plan": 8, "cplan": 3})
    raw.undeclare()
    writer.close()
    reader.close()


def test_a_bus_does_not_read_back_its_own_session_and_reads_the_others(two_sessions):
    # its companion hands what its own fish publish to their siblings itself
    sa, sb = two_sessions
    writer, reader = thinbus.ThinBus(sa, "demo", SPEC, write=True), thinbus.ThinBus(sb, "demo", SPEC)
    other = bus.Bus(sb, "demo")  # another companion's fish, on the other session
    writer.announce(3)
    wait_for_route(sa, sb)
    wait_for_route(sb, sa)
    plan = moving_plan([(0, 0), (0, 4), (4, 4)], T0)
    writer.publish_plan(plan)
    for _ in range(2):  # both forms reach the other session
        assert_same(bus.Plan.from_payload(next_message(reader, "plan").data), plan)
    pose = {"schema": bus.SCHEMA_POSE, "fleet": "demo", "fish": 4, "stamp": T0, "lat": 33.8, "lon": -118.39,
            "depth": 2.0, "heading": 90.0, "row": 1, "col": 2, "state": "running", "link": "ok", "armed": True,
            "mode": 3}
    other.publish("pose", pose)  # after the plan: the writer would have read that first
    seen: list[bus.Message] = []

    def heard_pose() -> bool:
        while not writer.inbox.empty():
            seen.append(writer.inbox.get())
        return any(m.topic == "pose" for m in seen)

    wait_until(heard_pose)
    assert [(m.topic, m.fish) for m in seen if m.topic != "alive"] == [("pose", 4)]  # nothing of fish 3
    for b in (writer, reader, other):
        b.close()
