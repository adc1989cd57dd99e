"""Fleet end to end over Zenoh: the emulator and one or three companion processes, real ports, real sessions.

Every test starts ``python -m sitl`` on an ephemeral base port and the
companion(s) with ephemeral Zenoh listen endpoints on loopback (multicast
scouting off), through `e2e.FleetRun`. A test-owned Zenoh session connects to
the companions' endpoints and records every sample under ``shoal/<fleet>/**``.
The verdict comes from two independent sources:

* the emulator's ``--summary`` (ground truth): zero collisions, every fish's
  final cell is its goal;
* `e2e.independent_conflicts`, which does not call `companion.fleet`: over
  every plan ever published, for each pair of fish and each pair of plans that
  were current at the same time, no vertex and no swap conflict.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import zenoh
from e2e import FleetRun, independent_conflicts
from procs import ROOT

from companion.bus import zenoh_config
from companion.compact import decode_plan
from companion.config import load_fleet
from companion.grid import load_map

pytestmark = pytest.mark.slow


def test_independent_check_finds_a_vertex_and_a_swap_and_respects_windows():
    a = {"fish": 1, "seq": 1, "stamp": 0.0, "cells": [[0, 0], [0, 1], [0, 2]], "times": [0.0, 1.0, 2.0]}
    b = {"fish": 2, "seq": 1, "stamp": 0.0, "cells": [[0, 2], [0, 1], [5, 5]], "times": [0.0, 1.2, 1.8]}
    assert independent_conflicts([a, b]) == [
        "vertex: fish 1 plan 1 and fish 2 plan 1 both in [0, 1] over (1.2, 1.8)",
        "swap: fish 1 plan 1 [0, 1]->[0, 2] and fish 2 plan 1 over (1.0, 1.2)",
    ]
    # fish 2 replans at t=0.5, before they meet: its first plan's future is no plan any more
    b2 = {"fish": 2, "seq": 2, "stamp": 0.5, "cells": [[0, 2], [1, 2], [2, 2]], "times": [0.5, 1.5, 2.5]}
    assert independent_conflicts([a, b, b2]) == []
    # a hand-over at the same instant is no conflict (margin 0, strict overlap)
    c = {"fish": 3, "seq": 1, "stamp": 0.0, "cells": [[0, 0], [9, 9]], "times": [-5.0, 0.0]}
    assert independent_conflicts([a, c]) == []


# --------------------------------------------------------------------------
# Scenarios
# --------------------------------------------------------------------------


def corridor_chart() -> np.ndarray:
    """7 x 16: two open rooms joined by a one-cell corridor on row 3, columns 6..9."""
    chart = np.zeros((7, 16), bool)
    chart[:, 6:10] = True
    chart[3, 6:10] = False
    return chart


CORRIDOR_FISH = [  # (id, start, heading_deg, goal): each must cross to the other room
    (1, (0, 0), 135.0, (6, 15)),
    (2, (0, 15), 225.0, (6, 0)),
]
UNCHARTED = (3, 4)  # in front of the corridor on fish 1's side, 3+ cells from its start


def intersection_chart() -> np.ndarray:
    """11 x 11: a plus of two three-cell-wide streets crossing in the middle."""
    chart = np.ones((11, 11), bool)
    chart[4:7, :] = False
    chart[:, 4:7] = False
    return chart


INTERSECTION_FISH = [  # each crosses the square on its own lane
    (1, (4, 0), 90.0, (4, 10)),
    (2, (0, 6), 180.0, (10, 6)),
    (3, (6, 10), 270.0, (6, 0)),
    (4, (10, 4), 0.0, (0, 4)),
]


def test_two_fish_swap_through_a_corridor_share_obstacles_and_serve_late_joiners(tmp_path):
    with FleetRun(tmp_path, 7, 16, corridor_chart(), CORRIDOR_FISH, uncharted=[UNCHARTED]) as run:
        run.wait_all_reached()
        # (c) a late joiner: one get() returns every fish's current plan
        conf = zenoh_config("peer", (), run.endpoints)
        conf.insert_json5("listen/endpoints", "[]")
        with zenoh.open(conf) as late:
            replies = [json.loads(r.ok.payload.to_bytes())
                       for r in late.get(f"shoal/{run.fleet}/fish/*/plan", timeout=5.0) if r.ok is not None]
        latest = run.recorder.latest()
        assert sorted(replies, key=lambda p: p["fish"]) == [latest[1], latest[2]]
        assert [p["status"] for p in replies] == ["reached", "reached"]
        # (d) a fish's sonar finds the uncharted cell (fish 1's, or fish 2's if it sees it first from the
        # corridor); the other fish hears of it and adds it to its own map
        finder = next((d["fish"] for k, d in run.recorder.samples if k.endswith("/obstacles")
                       and list(UNCHARTED) in d["cells"]), None)
        assert finder in (1, 2), [d for k, d in run.recorder.samples if k.endswith("/obstacles")]
        told = 3 - finder
        heard = [ln for ln in run.output().splitlines() if f"fish {told}: fish {finder}: obstacle cells added" in ln]
        assert any(list(UNCHARTED) in json.loads(ln.split("added ", 1)[1]) for ln in heard), run.output()[-4000:]
        run.assert_arrived_without_collisions()
        assert {(3, c) for c in range(6, 10)} <= run.shared_cells()  # both swam the corridor


def test_two_companions_with_compact_plans_swap_through_the_corridor(tmp_path):
    run = FleetRun(tmp_path, 7, 16, corridor_chart(), CORRIDOR_FISH, groups=[[1], [2]])
    for path in run.configs:
        path.write_text(path.read_text().replace("[zenoh]\n", '[zenoh]\nplan_encoding = "compact"\n'))
    with run:
        run.wait_all_reached()
        run.assert_arrived_without_collisions()
        spec = load_fleet(run.configs[0]).grid
        compact_plans = [decode_plan(data, run.fleet, int(k.split("/")[3]), spec)
                         for k, data in run.recorder.compact if k.endswith("/cplan")]
        json_plans = {(p["fish"], p["seq"]): p for p in run.recorder.plans()}
        assert {p.fish for p in compact_plans} == {1, 2}
        for plan in compact_plans:  # each compact plan is the JSON plan of the same seq, cell by cell
            same = json_plans[(plan.fish, plan.seq)]
            assert (list(map(list, plan.cells)), list(plan.times)) == (same["cells"], same["times"])
        assert "rejected" not in run.output()


def test_four_fish_cross_an_intersection(tmp_path):
    with FleetRun(tmp_path, 11, 11, intersection_chart(), INTERSECTION_FISH) as run:
        run.wait_all_reached()
        run.assert_arrived_without_collisions()
        assert {p["fish"] for p in run.recorder.plans()} == {1, 2, 3, 4}
        assert run.shared_cells() & {(r, c) for r in range(4, 7) for c in range(4, 7)}


def test_paper30_fleet_as_three_companion_processes(tmp_path):
    """The demo fleet (config/fleet.toml on paper30), one companion process per fish, peers over Zenoh."""
    import tomllib

    demo = tomllib.loads((ROOT / "config" / "fleet.toml").read_text())
    scenario = tomllib.loads((ROOT / "config" / "scenarios" / "paper30.toml").read_text())
    starts = {f["id"]: (tuple(f["start"]), f["heading_deg"]) for f in scenario["fish"]}
    fish = [(f["id"], *starts[f["id"]], tuple(f["goal"])) for f in demo["fish"]]
    planner = "[planner]\n" + "".join(f"{k} = {json.dumps(v)}\n" for k, v in demo["planner"].items())
    chart = load_map(ROOT / "config" / "maps" / "paper30.map")
    with FleetRun(tmp_path, 30, 30, chart, fish, groups=[[1], [2], [3]],
                  scenario=ROOT / "config" / "scenarios" / "paper30.toml", planner=planner) as run:
        run.wait_all_reached()
        run.assert_arrived_without_collisions()
        assert {p["fish"] for p in run.recorder.plans()} == {1, 2, 3}
