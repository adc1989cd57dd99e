"""A position glitch end to end: the emulator reports fish 1 5 m off for 1 s (``[[fish]] glitches``) while it swims.

The companion must not believe the jump (`companion.agent.glitch`): no replan
for it, no obstacles seen from the wrong place. The verdict: the companion's
log has the jump noticed and at most one replan after the start, the ground
truth shows the fish under way when it happened, 0 collisions and the fish at
its goal.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from e2e import FleetRun, chart_scenario_toml

pytestmark = pytest.mark.slow

ROWS, COLS = 10, 30
FISH = [(1, (5, 0), 90.0, (5, 29))]
GLITCH_T_S, GLITCH_S = 12.0, 1.0  # sim s: the fish sets off a few seconds in and arrives after ~40
GLITCH_NE_M = (3.0, 4.0)  # 5 m


def test_a_5_m_1_s_position_glitch_under_way_makes_at_most_one_replan(tmp_path):
    scenario = tmp_path / "scenario.toml"
    text = chart_scenario_toml(ROWS, COLS, [(f, s, h) for f, s, h, _ in FISH])
    glitch = f"glitches = [[{GLITCH_T_S}, {GLITCH_S}, {GLITCH_NE_M[0]}, {GLITCH_NE_M[1]}]]\n"
    scenario.write_text(text.replace("id = 1\n", "id = 1\n" + glitch))
    chart = np.zeros((ROWS, COLS), bool)
    with FleetRun(tmp_path, ROWS, COLS, chart, FISH, scenario=scenario) as run:
        run.wait_all_reached()
        run.assert_arrived_without_collisions()
        out = run.output()
    replans = [ln for ln in out.splitlines() if "fish 1: replan:" in ln and "replan: start" not in ln]
    assert len(replans) <= 1, replans
    assert "fish 1: position jumped 5." in out, out[-3000:]
    truth = [json.loads(ln) for ln in (tmp_path / "truth.jsonl").read_text().splitlines()]
    at = {r["t"]: r["east"] for r in truth if r.get("fish") == 1 and "east" in r}
    before = max(t for t in at if t <= GLITCH_T_S)
    after = min(t for t in at if t >= GLITCH_T_S + GLITCH_S)
    assert at[after] - at[before] > 0.5, (before, after, at[before], at[after])  # under way through the glitch
