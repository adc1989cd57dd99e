"""Restarts under a running fleet: the Zenoh router, and the emulator (every vehicle at once).

* Router restart: three companion processes, one fish each, are Zenoh
  clients of one `shoal router`, which the test kills (SIGKILL) while the
  fish cross and starts again on the same endpoint ``ROUTER_DOWN_S`` later.
  The companions must not exit; they lose the bus (fish near another hold),
  reconnect, replan when it is back, and all three arrive.
* Emulator restart: the emulator is killed (SIGKILL) while the fish swim and
  started again on the same ports; every vehicle comes back disarmed, with
  no mission, at its scenario start. The companion (one process, all fish)
  reconnects, finds each link back, replans from where each fish is, uploads,
  arms and starts it.

The verdict comes from the emulator's ``--summary`` (the restarted one: final
cells == goals, 0 collisions), the collisions the killed one logged (its
``--log`` is flushed every 0.5 wall s), and the margin-0 vertex/swap check of
`e2e.independent_conflicts` over every plan the recorder heard.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
from e2e import FleetRun, collision_events, independent_conflicts
from procs import free_port, launch
from test_bus_loss_e2e import COLS, FISH, ROWS, SPEEDUP  # three routes that cross in the middle

pytestmark = pytest.mark.slow

SWIM_BEFORE_S = 3.0  # wall s under way before the restart: a duration of the scenario, not a wait for an event
ROUTER_DOWN_S = 5.0
EMULATOR_DOWN_S = 2.0  # after every link is lost (3 s of silence)


def test_a_router_restarted_mid_run_is_rejoined_and_every_fish_arrives(tmp_path):
    router_at = f"tcp/127.0.0.1:{free_port()}"
    chart = np.zeros((ROWS, COLS), bool)
    with launch() as procs:
        router = procs.router(router_at, name="router-1")
        run = FleetRun(tmp_path, ROWS, COLS, chart, FISH, groups=[[1], [2], [3]], speedup=SPEEDUP,
                       client_of=[router_at] * 3, recorder_at=router_at)
        with run:
            for fid, comp in enumerate(run.companions, 1):
                comp.wait_for(f"fish {fid}: running (plan", 30.0)
            time.sleep(SWIM_BEFORE_S)
            router.kill()
            time.sleep(ROUTER_DOWN_S)
            procs.router(router_at, name="router-2")
            for fid, comp in enumerate(run.companions, 1):
                comp.wait_for(f"fish {fid}: bus back", 30.0)
            run.wait_all_reached()
            assert [c.running() for c in run.companions] == [True] * 3, run.output()[-3000:]
            run.assert_arrived_without_collisions()


def test_an_emulator_restarted_mid_run_has_every_fish_started_again_from_where_it_is(tmp_path):
    chart = np.zeros((ROWS, COLS), bool)
    run = FleetRun(tmp_path, ROWS, COLS, chart, FISH, speedup=SPEEDUP)
    with run:
        for fid in (1, 2, 3):
            run.companions[0].wait_for(f"fish {fid}: running (plan", 30.0)
        time.sleep(SWIM_BEFORE_S)
        run.sitl.kill()
        for fid in (1, 2, 3):  # until then a fish may still re-time its plan, on the old clock
            run.companions[0].wait_for(f"fish {fid}: lost (link lost", 10.0)
        run.recorder.drain()
        before = {f: p["seq"] for f, p in run.recorder.latest().items()}
        first_log = tmp_path / "truth.jsonl"
        first_collisions = collision_events(first_log)
        first_log.rename(tmp_path / "truth-first.jsonl")
        time.sleep(EMULATOR_DOWN_S)
        run.sitl = run.procs.emulator(run.scenario, speedup=run.speedup, base_port=run.base,
                                      summary=run.summary_path, truth_log=first_log, name="sitl-2")
        for fid in (1, 2, 3):
            run.companions[0].wait_for(f"fish {fid}: replan: link back", 30.0)
        run.wait_all_reached()
        assert run.companions[0].running(), run.output()[-3000:]
        # the plans made before the restart are on the killed emulator's clock, which at a speedup ran
        # ahead of the new one's (a real vehicle's UNIX time does not jump back): the plans before and
        # those after are each checked among themselves
        plans = run.recorder.plans()
        run.assert_arrived_without_collisions([p for p in plans if p["seq"] > before[p["fish"]]])
    assert independent_conflicts([p for p in plans if p["seq"] <= before[p["fish"]]]) == []
    assert first_collisions == []
    out = run.output()
    assert out.count("uploaded") >= 6, out[-3000:]  # every fish's mission again, on the new vehicles
