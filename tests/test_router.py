"""`shoal router` as real processes: a plan crosses a chain of two routers between client sessions, and a
companion in client mode started before its router waits for it."""

import json
import queue
import time

import pytest
import zenoh
from procs import Proc, free_port, free_port_base, launch, python_module

from companion import bus as busmod
from companion.bus import Plan
from companion.launch import fleet_toml, scenario_toml

pytestmark = pytest.mark.slow


def router(listen: str, *connect: str) -> Proc:
    args = ["--listen", listen] + [a for c in connect for a in ("--connect", c)]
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
        assert [Plan.from_payload(p) for p in receiver.query_plans(timeout_s=5.0)] == [plan]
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
