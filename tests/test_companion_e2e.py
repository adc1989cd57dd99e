"""End to end: the emulator (``python -m sitl``) and the companion (``python -m companion``) as real processes.

Each test writes a scenario and a fleet config into ``tmp_path`` with ephemeral
ports (the emulator's ``--base-port``, the companion's Zenoh listen endpoint),
runs them with `e2e.run_pair`, follows the companion's output lines, then stops
the emulator and judges by its ``--summary`` (ground truth), not by what the
companion believes.
"""

from __future__ import annotations

import json

import pytest
from e2e import MAPS, ground_truth, run_pair
from e2e import pair_fleet_toml as fleet_toml

from companion.launch import scenario_toml

pytestmark = pytest.mark.slow


def test_one_fish_crosses_the_paper_map(tmp_path):
    fleet = lambda base: fleet_toml(30, 30, [(1, (29, 29))], base, chart=MAPS / "paper30.map")  # noqa: E731
    scenario = scenario_toml(30, 30, [(1, (0, 0), 135.0)], f'\n[obstacles]\nmap = "{MAPS / "paper30.map"}"\n')
    with run_pair(tmp_path, scenario, fleet) as (comp, summary, sitl):
        comp.wait_for("fish 1: uploaded", 30)
        comp.wait_for("fish 1: reached", 40)
        truth = ground_truth(comp, sitl, summary)
    assert truth["collisions"] == 0
    assert truth["fish"]["1"]["final_cell"] == [29, 29]
    assert truth["fish"]["1"]["collisions"] == 0


# 12 x 16 open water; fish 1 swims east along row 2 towards (2, 14). Column 9, rows 0..7,
# is a wall in the water that the chart does not have: the straight route runs into it.
# It is 7.5 m from the start, beyond the 5 m sonar, so the first plan goes straight.
WALL_SCENARIO = scenario_toml(12, 16, [(1, (2, 1), 90.0)], "\n[[uncharted]]\nrects = [[0, 9, 7, 9]]\n")


def test_uncharted_wall_is_found_by_sonar_and_avoided(tmp_path):
    fleet = lambda base: fleet_toml(12, 16, [(1, (2, 14))], base)  # noqa: E731
    # speedup 4: the companion reacts in wall time; at 8 the fish swims 6.4 m per wall second
    with run_pair(tmp_path, WALL_SCENARIO, fleet, speedup=4) as (comp, summary, sitl):
        first = comp.wait_for("fish 1: uploaded", 30).rstrip("\n")
        added = comp.wait_for("fish 1: sonar: obstacle cells added", 30).rstrip("\n")
        replan = comp.wait_for("fish 1: replan: obstacle at", 30).rstrip("\n")
        comp.wait_for("fish 1: reached", 40)
        truth = ground_truth(comp, sitl, summary)
        lines = comp.lines
    uploads = [i for i, line in enumerate(lines) if "fish 1: uploaded" in line]
    assert len(uploads) >= 2, "\n".join(lines)  # the first mission and the replan's
    assert lines.index(first) < lines.index(added) < lines.index(replan) < uploads[-1]
    seen = {tuple(c) for line in lines if "fish 1: sonar: obstacle cells added" in line
            for c in json.loads(line.split("added ", 1)[1])}
    wall = {(r, 9) for r in range(8)}
    assert seen & wall, seen
    # echoes land on the wall or, with the pose a little stale at speedup 8, in the cell before it
    assert all(min(abs(r - w[0]) + abs(c - w[1]) for w in wall) <= 1 for r, c in seen), seen
    assert truth["collisions"] == 0
    assert truth["fish"]["1"]["final_cell"] == [2, 14]
    # round the wall's end at row 7 and back: longer than the straight 13 m by about 2 x 5 m
    assert truth["fish"]["1"]["distance_m"] > 13.0 + 5.0


def test_moving_obstacle_across_the_route_is_avoided(tmp_path):
    # a shuttle between (2, 6) and (8, 6) at 0.3 m/s: it crosses fish 1's straight route along row 5
    # every 20 s, so whatever the phase when the companion connects, the fish meets it.
    # Speedup 4, not 8: the companion reacts in wall time (debounce, ticks), and at 8 the
    # obstacle moves 2.4 m per wall second, too far between a sighting and the new mission.
    extra = "\n[[moving]]\ncells = [[2, 6], [8, 6]]\nspeed_mps = 0.3\n"
    scenario = scenario_toml(12, 12, [(1, (5, 1), 90.0)], extra)
    fleet = lambda base: fleet_toml(12, 12, [(1, (5, 10))], base)  # noqa: E731
    with run_pair(tmp_path, scenario, fleet, speedup=4) as (comp, summary, sitl):
        comp.wait_for("fish 1: uploaded", 30)
        comp.wait_for("fish 1: replan: obstacle at", 30)
        comp.wait_for("fish 1: reached", 40)
        truth = ground_truth(comp, sitl, summary)
    assert truth["collisions"] == 0
    assert truth["fish"]["1"]["collisions"] == 0
    assert truth["fish"]["1"]["final_cell"] == [5, 10]


def test_unreachable_goal_holds_while_the_other_fish_arrives(tmp_path):
    # enclosed10.map: (7, 7) is walled in by row 5 and column 5 (charted, so both sides know)
    chart = MAPS / "enclosed10.map"
    scenario = scenario_toml(10, 10, [(1, (0, 0), 90.0), (2, (0, 9), 180.0)], f'\n[obstacles]\nmap = "{chart}"\n')
    fleet = lambda base: fleet_toml(10, 10, [(1, (7, 7)), (2, (4, 9))], base, chart=chart)  # noqa: E731
    with run_pair(tmp_path, scenario, fleet) as (comp, summary, sitl):
        hold = comp.wait_for("fish 1: holding", 30)
        comp.wait_for("fish 2: reached", 40)
        truth = ground_truth(comp, sitl, summary)
        lines = comp.lines
    assert "status no_path" in hold
    assert not any("fish 1: uploaded" in line for line in lines), "\n".join(lines)
    assert truth["collisions"] == 0
    assert truth["fish"]["1"]["final_cell"] == [0, 0]
    assert truth["fish"]["1"]["distance_m"] == pytest.approx(0.0, abs=0.05)
    assert truth["fish"]["2"]["final_cell"] == [4, 9]
    assert truth["fish"]["2"]["collisions"] == 0
