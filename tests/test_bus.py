"""Bus schemas, HMAC tags and the reader's checks (companion.bus), on a real Zenoh session with no network."""

import json

import pytest
import zenoh

from companion import bus as busmod
from companion.bus import (
    PayloadError,
    encode,
    key,
    parse_key,
    sign,
    validate_plan,
    verify,
)


def good_plan(**over):
    d = {
        "schema": busmod.SCHEMA_PLAN, "fleet": "t", "fish": 2, "seq": 3, "stamp": 100.0, "status": "planned",
        "start": [0, 0], "goal": [0, 2], "cells": [[0, 0], [0, 1], [0, 2]], "times": [100.0, 101.25, 102.5],
        "waypoints": [{"lat": 1.0, "lon": 2.0, "depth": 2.0, "row": 0, "col": 0},
                      {"lat": 1.0, "lon": 2.1, "depth": 2.0, "row": 0, "col": 2}],
        "length_m": 2.0, "planner": {"algorithm": "aco", "elapsed_s": 0.01},
    }
    d.update(over)
    return d


@pytest.fixture
def bus():
    conf = busmod.zenoh_config("peer")  # no listen, no connect, multicast scouting off: an island
    conf.insert_json5("listen/endpoints", "[]")
    with zenoh.open(conf) as session:
        b = busmod.Bus(session, "t")
        yield b
        b.close()


def test_key_and_parse_key_round_trip():
    assert key("t", 7, "pose") == "shoal/t/fish/7/pose"
    assert parse_key("shoal/t/fish/7/pose") == ("t", 7, "pose")
    assert parse_key("shoal/t/fish/x/pose") is None
    assert parse_key("shoal/t/boat/7/pose") is None


def test_valid_plan_passes_and_unknown_fields_are_ignored():
    d = good_plan(extra={"anything": 1})
    assert validate_plan(d) is d


def test_a_plan_value_is_its_payload_and_back():
    d = good_plan(replans=4, planned_round={"1": 9}, react_s=2.5)
    plan = busmod.Plan.from_payload(validate_plan(d))
    assert plan.react_s == 2.5
    assert (plan.fish, plan.seq, plan.cells, plan.times) == (2, 3, ((0, 0), (0, 1), (0, 2)), (100.0, 101.25, 102.5))
    assert plan.waypoints[1] == busmod.Waypoint(1.0, 2.1, 2.0, 0, 2) and plan.moving
    assert plan.payload() == d
    assert "planned_round" not in busmod.Plan.from_payload(good_plan()).payload()  # not known: not sent


@pytest.mark.parametrize("field, value, words", [
    ("seq", -1, "seq"),
    ("seq", "3", "'seq'"),
    ("status", "swimming", "status"),
    ("start", [0], "'start'"),
    ("goal", [0, 1.5], "'goal'"),
    ("cells", [[0, 0], [0]], "'cells'"),
    ("times", [100.0, 101.0], "times"),
    ("times", [100.0, 99.0, 102.0], "times must not decrease"),
    ("waypoints", [{"lat": 1.0}], "waypoints[0]"),
    ("length_m", None, "'length_m'"),
    ("planner", [], "'planner'"),
    ("planned_round", [3], "planned_round"),
    ("planned_round", {"3": "17"}, "planned_round"),
    ("replans", "many", "replans"),
    ("react_s", -0.1, "react_s must be seconds in [0, 600]"),
    ("react_s", float("nan"), "react_s"),
    ("react_s", 601, "react_s"),
    ("react_s", True, "react_s"),
])
def test_validate_plan_errors_name_the_field(field, value, words):
    with pytest.raises(PayloadError) as exc:
        validate_plan(good_plan(**{field: value}))
    assert words in str(exc.value)


def test_planned_round_is_optional():
    assert "planned_round" not in good_plan()
    d = good_plan(planned_round={"3": 1797309898263})
    assert validate_plan(d) is d


def test_validate_plan_missing_field_is_named():
    d = good_plan()
    del d["times"]
    with pytest.raises(PayloadError, match="missing field 'times'"):
        validate_plan(d)


def test_bool_is_not_an_integer_seq():
    with pytest.raises(PayloadError, match="'seq'"):
        validate_plan(good_plan(seq=True))


def test_sign_then_verify_and_tampering_fails():
    k = bytes(range(16))
    d = sign(good_plan(), k)
    assert len(d["tag"]) == 64
    assert verify(d, k)
    assert not verify(d, bytes(16))
    assert not verify({**d, "seq": 4}, k)
    assert not verify(good_plan(), k)  # no tag at all
    assert verify(json.loads(encode(d)), k)  # the tag survives the wire encoding


def test_parse_accepts_a_good_plan(bus):
    msg = bus._parse("shoal/t/fish/2/plan", encode(good_plan()))
    assert (msg.topic, msg.fish, msg.data["seq"]) == ("plan", 2, 3)
    assert bus.rejected == {}


@pytest.mark.parametrize("k, payload", [
    ("shoal/t/fish/2/plan", b"{not json"),
    ("shoal/t/fish/2/plan", b"\xff\xfe"),
    ("shoal/t/fish/2/plan", b"[1, 2]"),
    ("shoal/t/fish/2/plan", encode(good_plan(fleet="other"))),
    ("shoal/t/fish/2/plan", encode(good_plan(fish=3))),
    ("shoal/t/fish/2/plan", encode(good_plan(schema="shoal.pose/1"))),
    ("shoal/t/fish/2/plan", encode(good_plan(status="lost"))),
])
def test_parse_rejects_and_counts(bus, k, payload):
    assert bus._parse(k, payload) is None
    assert bus.rejected == {"plan": 1}


def test_parse_counts_per_topic(bus):
    pose = {"schema": busmod.SCHEMA_POSE, "fleet": "x", "fish": 2, "stamp": 1.0}
    assert bus._parse("shoal/t/fish/2/pose", encode(pose)) is None
    assert bus._parse("shoal/t/fish/2/plan", b"") is None
    assert bus._parse("shoal/t/fish/2/plan", b"") is None
    assert bus.rejected == {"pose": 1, "plan": 2}


def test_parse_ignores_keys_outside_the_key_space(bus):
    assert bus._parse("shoal/t/fish/2/unknown", b"{}") is None
    assert bus._parse("other/t/fish/2/plan", b"{}") is None
    assert bus.rejected == {}


def test_parse_with_fleet_key_needs_a_valid_tag(bus):
    k = bytes(range(16))
    bus.fleet_key = k
    assert bus._parse("shoal/t/fish/2/plan", encode(good_plan())) is None
    assert bus.rejected == {"plan": 1}
    msg = bus._parse("shoal/t/fish/2/plan", encode(sign(good_plan(), k)))
    assert msg is not None and msg.data["tag"]


def test_obstacle_and_pose_payloads_are_checked_field_by_field():
    from companion.bus import PayloadError, validate_obstacles, validate_pose

    validate_obstacles({"cells": [[1, 2]], "cleared": [[3, 4]]})
    with pytest.raises(PayloadError, match="'cleared'"):
        validate_obstacles({"cells": [], "cleared": [["a", 1]]})
    with pytest.raises(PayloadError, match="'cells'"):
        validate_obstacles({"cells": "everything"})
    validate_pose({"row": 1, "col": 2, "lat": 33.8, "lon": -118.4})
    with pytest.raises(PayloadError, match="'row'"):
        validate_pose({"row": 1.5, "col": 2, "lat": 33.8, "lon": -118.4})
    with pytest.raises(PayloadError, match="off the globe"):
        validate_pose({"row": 1, "col": 2, "lat": 91.0, "lon": -118.4})
