"""The fleet in Foxglove, end to end: `shoal demo`'s MCAP recordings read back, and a live WebSocket client.

Two fish on an open 10 x 10 grid of 1 m cells cross it: fish 1 from [0, 0] to
[9, 9], fish 2 from [9, 0] to [0, 9]. The recordings are read with the `mcap`
reader (protobuf messages decoded with `mcap_protobuf` from the schemas in
the file), the live view with the `websockets` client speaking the Foxglove
WebSocket protocol; both against real processes on ephemeral loopback ports.
"""

from __future__ import annotations

import asyncio
import base64
import json
import math
import struct
import time

import numpy as np
import pytest
import websockets
from e2e import PLANNER, FleetRun
from mcap.reader import make_reader
from mcap.records import Schema
from mcap_protobuf.decoder import DecoderFactory
from procs import Proc, free_port, free_port_base, python_module

from companion.grid import GridSpec
from companion.launch import ORIGIN, fleet_toml, scenario_toml

pytestmark = pytest.mark.slow

ROWS = COLS = 10
SPEC = GridSpec(rows=ROWS, cols=COLS, cell_m=1.0, origin_lat=ORIGIN[0], origin_lon=ORIGIN[1])
FISH = [(1, (0, 0), 90.0, (9, 9)), (2, (9, 0), 90.0, (0, 9))]  # id, start, heading, goal
GOALS = {fid: goal for fid, _, _, goal in FISH}
DEMO_TIMEOUT_S = 120


def read_mcap(path) -> dict[str, list[tuple[str, int, object]]]:
    """Every message of an MCAP file by topic: (schema name, log time ns, decoded message), in log-time order."""
    out: dict[str, list] = {}
    decoders = DecoderFactory()  # one per file: it keeps the message classes by the file's schema ids
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            decoded = json.loads(message.data) if channel.message_encoding == "json" else \
                decoders.decoder_for("protobuf", schema)(message.data)
            out.setdefault(channel.topic, []).append((schema.name if schema else "", message.log_time, decoded))
    return out


def cell_of(fix) -> tuple[int, int]:
    return SPEC.latlon_to_cell(fix.latitude, fix.longitude)


def seconds(fix) -> float:
    return fix.timestamp.seconds + fix.timestamp.nanos * 1e-9


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    """One `shoal demo` run on the two-fish grid; its output directory."""
    tmp = tmp_path_factory.mktemp("demo")
    base = free_port_base(3)
    (tmp / "scenario.toml").write_text(scenario_toml(ROWS, COLS, [(f, s, h) for f, s, h, _ in FISH]))
    (tmp / "fleet.toml").write_text(fleet_toml(f"fox{base}", ROWS, COLS, sorted(GOALS.items()), base,
                                               f"tcp/127.0.0.1:{free_port()}", planner=PLANNER))
    out = tmp / "out"
    args = python_module("companion.cli", "demo", "--scenario", str(tmp / "scenario.toml"), "--config",
                         str(tmp / "fleet.toml"), "--out", str(out), "--base-port", str(base),
                         "--timeout", str(DEMO_TIMEOUT_S))
    with Proc(args, name="demo") as proc:
        proc.wait_for("demo OK", DEMO_TIMEOUT_S + 30)
        assert proc.popen.wait(30) == 0, proc.output()
    return out


def test_the_demo_recording_has_every_fish_on_the_well_known_schemas_following_its_truth(demo):
    fleet, truth = read_mcap(demo / "fleet.mcap"), read_mcap(demo / "truth.mcap")
    assert {t: msgs[0][0] for t, msgs in fleet.items() if not t.startswith("/fish/")} == {
        "/tf": "foxglove.FrameTransforms", "/scene": "foxglove.SceneUpdate", "/chart": "foxglove.Grid"}
    for fid, goal in GOALS.items():
        poses, plans = fleet[f"/fish/{fid}/pose"], fleet[f"/fish/{fid}/plan"]
        assert {s for s, _, _ in poses} == {"foxglove.LocationFix"}
        assert fleet[f"/fish/{fid}/status"][0][0] == "shoal.status"
        assert {s for s, _, _ in plans} == {"foxglove.GeoJSON"}
        assert all(SPEC.contains(cell_of(fix)) for _, _, fix in poses)
        true = [(seconds(fix), fix) for _, _, fix in truth[f"/truth/{fid}/pose"]]
        times = np.array([t for t, _ in true])
        off = []
        for _, _, fix in poses:  # the truth record nearest in time (10 Hz of sim time)
            _, near = true[int(np.argmin(np.abs(times - seconds(fix))))]
            (r, c), (tr, tc) = cell_of(fix), cell_of(near)
            off.append(max(abs(r - tr), abs(c - tc)))
        # the diagonal (12.7 m at 0.8 m/s) takes about 4 s of wall time at the demo's speedup 4, and poses
        # come at 2 Hz of wall time: some 8 of them, fewer on a loaded machine; 5 still make a track
        assert len(poses) >= 5 and max(off) <= 1, off
        lines = [f for _, _, m in plans for f in json.loads(m.geojson)["features"]
                 if f["geometry"]["type"] == "LineString"]
        lon, lat = lines[-1]["geometry"]["coordinates"][-1]
        assert SPEC.latlon_to_cell(lat, lon) == goal
        assert json.loads(plans[-1][2].geojson)["features"] == []  # cleared: the fish arrived


def test_the_emulator_truth_and_the_monitor_recording_agree_on_each_fish_final_cell(demo):
    fleet, truth = read_mcap(demo / "fleet.mcap"), read_mcap(demo / "truth.mcap")
    summary = json.loads((demo / "sitl-summary.json").read_text())
    finals = {fid: (cell_of(fleet[f"/fish/{fid}/pose"][-1][2]), cell_of(truth[f"/truth/{fid}/pose"][-1][2]),
                    tuple(summary["fish"][str(fid)]["final_cell"])) for fid in GOALS}
    assert finals == {fid: (goal, goal, goal) for fid, goal in GOALS.items()}
    assert [e for _, _, e in truth.get("/truth/events", []) if e["event"] == "collision"] == []


def test_a_clean_demo_shows_no_rejected_input_for_any_fish(demo):
    fleet = read_mcap(demo / "fleet.mcap")
    for fid in GOALS:
        statuses = [m for _, _, m in fleet[f"/fish/{fid}/status"]]
        assert statuses and [m["rejected"] for m in statuses] == [0] * len(statuses), statuses[-1]


# --------------------------------------------------------------------------
# The live view
# --------------------------------------------------------------------------


async def _foxglove_client(port: int, topic: str, want: int, timeout_s: float):
    """Connect with subprotocol foxglove.sdk.v1, collect the advertised channels, subscribe to ``topic``
    and return (channels by topic, schema of topic, payloads of the first ``want`` messages)."""
    async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"]) as ws:
        assert ws.subprotocol == "foxglove.sdk.v1"
        channels: dict[str, dict] = {}
        payloads: list[bytes] = []
        deadline = time.monotonic() + timeout_s
        subscribed = False
        while len(payloads) < want:
            msg = await asyncio.wait_for(ws.recv(), max(0.1, deadline - time.monotonic()))
            if isinstance(msg, str):
                m = json.loads(msg)
                if m["op"] == "advertise":
                    channels.update({c["topic"]: c for c in m["channels"]})
            elif msg[0] == 1 and struct.unpack_from("<I", msg, 1)[0] == 7:  # message data, our subscription
                payloads.append(msg[13:])
            if not subscribed and topic in channels:
                await ws.send(json.dumps({"op": "subscribe",
                                          "subscriptions": [{"id": 7, "channelId": channels[topic]["id"]}]}))
                subscribed = True
        return channels, payloads


async def _offer_only(port: int, subprotocol: str) -> str:
    try:
        async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=[subprotocol]):
            return "accepted"
    except websockets.exceptions.InvalidStatus as exc:
        return f"refused {exc.response.status_code}"


def test_a_foxglove_client_sees_every_topic_subscribes_to_a_pose_and_receives_it(tmp_path):
    port = free_port()
    with FleetRun(tmp_path, ROWS, COLS, np.zeros((ROWS, COLS), bool), FISH) as run:
        monitor = run.procs.monitor(run.configs[0], foxglove=f"127.0.0.1:{port}", mcap=tmp_path / "live.mcap",
                                    name="monitor")
        assert f"ws://127.0.0.1:{port}" in monitor.wait_for("Foxglove live view")
        channels, payloads = asyncio.run(_foxglove_client(port, "/fish/1/pose", want=3, timeout_s=60))
        refused = asyncio.run(_offer_only(port, "foxglove.websocket.v1"))
        assert monitor.stop() == 0  # SIGTERM: the recording is finished, its summary written
    with open(tmp_path / "live.mcap", "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics.message_count > 0
    expected = {"/tf": "foxglove.FrameTransforms", "/scene": "foxglove.SceneUpdate", "/chart": "foxglove.Grid"}
    for fid in GOALS:
        expected.update({f"/fish/{fid}/pose": "foxglove.LocationFix", f"/fish/{fid}/plan": "foxglove.GeoJSON",
                         f"/fish/{fid}/status": "shoal.status"})
    assert {t: c["schemaName"] for t, c in channels.items()} == expected
    pose = channels["/fish/1/pose"]
    schema = Schema(id=1, name=pose["schemaName"], encoding="protobuf", data=base64.b64decode(pose["schema"]))
    decode = DecoderFactory().decoder_for("protobuf", schema)
    fixes = [decode(p) for p in payloads]
    assert len(fixes) == 3 and all(SPEC.contains(cell_of(f)) and math.isfinite(f.altitude) for f in fixes)
    assert fixes[0].altitude == -2.0  # 2 m deep
    assert refused == "refused 400"  # foxglove-sdk 0.30's server speaks only foxglove.sdk.v1
