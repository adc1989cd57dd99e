"""`shoal router` as real processes: a plan crosses a chain of two routers between client sessions, and a
companion in client mode started before its router waits for it."""

import json
import queue
import time
from pathlib import Path

import pytest
import zenoh
from procs import Proc, free_port, free_port_base, launch, python_module

from companion import bus as busmod
from companion import thinbus
from companion.bus import Plan
from companion.launch import fleet_toml, scenario_toml

pytestmark = pytest.mark.slow


def router(listen: str, *connect: str) -> Proc:
    """``connect``: endpoints to link to, and any further ``shoal router`` options after them."""
    options = [i for i, c in enumerate(connect) if c.startswith("--")]
    cut = options[0] if options else len(connect)
    args = ["--listen", listen] + [a for c in connect[:cut] for a in ("--connect", c)] + list(connect[cut:])
    proc = Proc(python_module("companion.cli", "router", *args), name=f"router {listen}")
    proc.wait_for("shoal-router ready", timeout_s=30.0)
    return proc


def client(endpoint: str):
    return zenoh.open(busmod.zenoh_config("client", connect=[endpoint]))


def test_a_plan_crosses_two_linked_routers():
    a, b = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    with router(a), router(b, a), client(a) as sender_session, client(b) as receiver_session:
        sender = busmod.Bus(sender_session, "t")
        receiver = busmod.Bus(receiver_session, "t")
        plan = Plan("t", 3, 41, 1000.0, "planned", (0, 0), (0, 2), ((0, 0), (0, 1), (0, 2)), (1000.0, 1001.25, 1002.5),
                    (busmod.Waypoint(33.8, -118.4, 2.0, 0, 0), busmod.Waypoint(33.8, -118.39998, 2.0, 0, 2)),
                    2.0, {"algorithm": "astar"}, 0, {"1": 7})
        deadline = time.monotonic() + 20.0
        got = None
        while got is None and time.monotonic() < deadline:  # routes take a moment to propagate
            sender.publish("plan", plan.payload())
            try:
                msg = receiver.inbox.get(timeout=0.5)
            except queue.Empty:
                continue
            if msg.topic == "plan":
                got = msg
        assert got is not None, "no plan crossed the routers within 20 s"
        assert Plan.from_payload(got.data) == plan
        # and a late joiner on the far side gets it from the sender's queryable, through both routers
        sender.announce(3)
        sender.publish("plan", plan.payload())
        replies, deadline = [], time.monotonic() + 20.0
        while not replies and time.monotonic() < deadline:  # the queryable's route propagates like the subscriber's
            replies = receiver.query_plans(timeout_s=2.0)
        assert [Plan.from_payload(p) for p in replies] == [plan]
        receiver.close()
        sender.close()


def test_a_bad_endpoint_is_one_line_and_exit_2():
    proc = Proc(python_module("companion.cli", "router", "--listen", "tcp/nowhere"), name="router")
    assert proc.popen.wait(timeout=30) == 2
    lines = [line for line in proc.output().splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("shoal router: cannot open a router with listen=['tcp/nowhere']")


def test_a_client_companion_started_before_its_router_waits_for_it_and_its_fish_arrives(tmp_path):
    rows, cols = 10, 10
    base, router_at = free_port_base(1), f"tcp/127.0.0.1:{free_port()}"
    (tmp_path / "scenario.toml").write_text(scenario_toml(rows, cols, [(1, (1, 1), 90.0)]))
    text = fleet_toml("late", rows, cols, [(1, (8, 8))], base, "unused", [router_at])
    (tmp_path / "fleet.toml").write_text(text.replace('mode = "peer"\nlisten = ["unused"]', 'mode = "client"\nlisten = []'))
    summary = tmp_path / "summary.json"
    with launch() as procs:
        procs.emulator(tmp_path / "scenario.toml", speedup=4, base_port=base, summary=summary, name="sitl")
        comp = procs.companion(tmp_path / "fleet.toml", ready=f"waiting for a router at {router_at}")
        time.sleep(10.0)  # the router is down for this long: the companion must still be there, not planning
        assert comp.running() and "fish 1: replan" not in comp.output(), comp.output()
        procs.router(router_at)
        comp.wait_for("companion ready", 30.0)
        comp.wait_for("fish 1: reached", 60.0)
    truth = json.loads(summary.read_text())
    assert truth["collisions"] == 0 and truth["fish"]["1"]["final_cell"] == [8, 8]


def test_a_gateway_keeps_the_json_topics_off_a_thin_link_and_passes_the_compact_ones(tmp_path):
    """The vehicle's router (config/zenoh/thin-gateway.json5, its subject the far router's zid instead of
    a modem interface, all of this being on loopback) passes a compact fleet's plan to the far side in
    the compact form only; a JSON subscriber on the vehicle's side has the JSON form."""
    from companion import compact
    from companion.grid import GridSpec

    far_zid = "5a11"
    gateway = (Path(__file__).parent.parent / "config/zenoh/thin-gateway.json5").read_text()
    vehicle_conf = tmp_path / "vehicle.json5"
    vehicle_conf.write_text(gateway.replace('interfaces: ["ppp0"]', f'zids: ["{far_zid}"]'))
    far_conf = tmp_path / "far.json5"
    far_conf.write_text(json.dumps({"id": far_zid}))
    v, f = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    spec = GridSpec(4, 4, 1.0, 33.8, -118.4)
    stamp, stops = compact.quantize(1000.0, [((0.5, 0.5), 1000.0, 1000.0), ((0.5, 2.5), 1002.5, 1002.5)])
    cells, times = compact.swept(stops, 0)
    plan = Plan("t", 3, 41, stamp, "planned", (0, 0), (0, 2), cells, times,
                (busmod.waypoint(spec, (0, 0)), busmod.waypoint(spec, (0, 2))), 2.0, {}, 0, None, stops=stops)
    with router(v, "--config", str(vehicle_conf)), router(f, v, "--config", str(far_conf)), \
            client(v) as vs, client(v) as local_s, client(f) as far_s:
        sender = thinbus.ThinBus(vs, "t", spec, write=True)
        local, far = busmod.Bus(local_s, "t"), thinbus.ThinBus(far_s, "t", spec)
        heard = {"local": set(), "far": set()}
        raw = far_s.declare_subscriber("shoal/t/fish/*/*", lambda s: heard["far"].add(str(s.key_expr).split("/")[-1]))
        deadline = time.monotonic() + 20.0
        while not ({"plan"} <= heard["local"] and {"cplan"} <= heard["far"]) and time.monotonic() < deadline:
            sender.publish_plan(plan)  # routes take a moment to propagate
            time.sleep(0.3)
            while not local.inbox.empty():
                heard["local"].add(local.inbox.get().topic)
        assert "plan" in heard["local"] and heard["far"] == {"cplan"}
        msg = next(m for m in iter(lambda: far.inbox.get(timeout=5.0), None) if m.topic == "plan")
        assert (Plan.from_payload(msg.data).cells, Plan.from_payload(msg.data).times) == (plan.cells, plan.times)
        raw.undeclare()
        for b in (sender, local, far):
            b.close()
