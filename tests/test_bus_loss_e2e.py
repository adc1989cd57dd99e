"""Bus loss end to end: one companion of three loses its router for 10 s while the fish cross.

Three companion processes, one fish each, are Zenoh clients of one `shoal
router`; fish 1's companion reaches it through a `netcut.Relay`, which the
test cuts (every connection dropped, new ones refused) and restores 10 s
later. The verdict comes from the emulator's ground truth (``--summary``:
final cells == goals, 0 collisions; ``--log``: where fish 1 was), the
margin-0 vertex/swap check of `e2e.independent_conflicts` over every plan the
recorder heard, and the companion's log:

* fish 1 holds (POSHOLD, state ``bus_lost``) within ``bus_timeout_s`` + 1 s
  of the cut, and does not move until the bus is back;
* when it is back, it replans ("bus back") and all three arrive.
"""

from __future__ import annotations

import json
import time
from datetime import datetime
from pathlib import Path

import numpy as np
import pytest
from e2e import FleetRun
from netcut import Relay
from procs import free_port, launch

pytestmark = pytest.mark.slow

ROWS, COLS = 10, 30
FISH = [  # (id, start, heading_deg, goal): the three routes cross in the middle
    (1, (1, 0), 90.0, (8, 29)),
    (2, (8, 0), 90.0, (1, 29)),
    (3, (5, 0), 90.0, (5, 29)),
]
SPEEDUP = 2
BUS_TIMEOUT_S = 3.0  # the default
CUT_S = 10.0
SWIM_BEFORE_CUT_S = 2.0  # wall s under way before the cut: fish 1 stops a few cells before the crossing
HOLD_TOLERANCE_M = 0.05


def last_truth_t(path: Path) -> float:
    """The sim time of the last ground-truth record written (the file is flushed every 0.5 wall s)."""
    lines = path.read_text().splitlines()
    return max(json.loads(ln)["t"] for ln in lines[-20:] if '"t"' in ln)


def log_time(line: str) -> float:
    """The wall time of a companion log line (``%(asctime)s``: local time, milliseconds after a comma)."""
    return datetime.strptime(line[:23], "%Y-%m-%d %H:%M:%S,%f").timestamp()


def test_a_companion_that_loses_the_bus_holds_its_fish_and_replans_when_it_is_back(tmp_path):
    router_port = free_port()
    router_at = f"tcp/127.0.0.1:{router_port}"
    relay = Relay(router_port)
    chart = np.zeros((ROWS, COLS), bool)
    with launch() as procs:
        procs.router(router_at)
        run = FleetRun(tmp_path, ROWS, COLS, chart, FISH, groups=[[1], [2], [3]], speedup=SPEEDUP,
                       client_of=[relay.endpoint, router_at, router_at], recorder_at=router_at)
        with run:
            for fid, comp in enumerate(run.companions, 1):
                comp.wait_for(f"fish {fid}: running (plan", 30.0)
            time.sleep(SWIM_BEFORE_CUT_S)  # the fish swim on: a duration of the scenario, not a wait for an event
            truth = tmp_path / "truth.jsonl"
            cut_wall, cut_sim = time.time(), last_truth_t(truth)
            relay.cut()
            held = run.companions[0].wait_for("fish 1: bus_lost (", BUS_TIMEOUT_S + 5.0)
            time.sleep(CUT_S - (time.time() - cut_wall))  # the cut lasts this long
            restore_sim = last_truth_t(truth)
            relay.restore()
            run.companions[0].wait_for("fish 1: replan: bus back", 20.0)
            run.wait_all_reached()
            run.assert_arrived_without_collisions()
            out = run.output()
    relay.close()

    held_after_s = log_time(held) - cut_wall
    assert held_after_s <= BUS_TIMEOUT_S + 1.0, (held_after_s, held)
    # ground truth: fish 1 stands still from the cut + bus_timeout_s + 1 s (+1 sim s the log may lag)
    # until the bus is back
    since = cut_sim + (BUS_TIMEOUT_S + 1.0) * SPEEDUP + 1.0
    at = [(r["north"], r["east"]) for r in map(json.loads, truth.read_text().splitlines())
          if r.get("fish") == 1 and "north" in r and since <= r["t"] <= restore_sim]
    assert len(at) > 10 * 0.8 * (restore_sim - since), (len(at), since, restore_sim)
    moved = max(abs(n - at[0][0]) + abs(e - at[0][1]) for n, e in at)
    assert moved <= HOLD_TOLERANCE_M, (moved, since, restore_sim)
    # the other two heard fish 1 go quiet and kept clear of where it may have stopped
    assert "fish 1 not heard for" in out, out[-3000:]
