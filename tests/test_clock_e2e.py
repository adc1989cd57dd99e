"""Clock agreement end to end: one of three fish reports a UNIX time 2 s ahead (``[[fish]] clock_offset_s``).

One companion process serves the three fish, each on its own MAVLink link and
so on its own vehicle's clock. The verdict: the companion says so in one log
line within 10 s of that fish's position becoming valid, fish 2's status
carries its offset to the fleet (``clock``), the other two list fish 2 among
the clocks that disagree with theirs, and the emulator's ground truth has 0
collisions and every fish at its goal.
"""

from __future__ import annotations

import numpy as np
import pytest
from e2e import FleetRun, chart_scenario_toml
from test_bus_loss_e2e import FISH, log_time

pytestmark = pytest.mark.slow

ROWS, COLS = 10, 30
OFFSET_S = 2.0
DETECT_S = 10.0


def test_a_fish_whose_clock_is_off_is_found_reported_and_planned_round(tmp_path):
    scenario = tmp_path / "scenario.toml"
    text = chart_scenario_toml(ROWS, COLS, [(f, s, h) for f, s, h, _ in FISH])
    scenario.write_text(text.replace("id = 2\n", f"id = 2\nclock_offset_s = {OFFSET_S}\n"))
    chart = np.zeros((ROWS, COLS), bool)
    with FleetRun(tmp_path, ROWS, COLS, chart, FISH, scenario=scenario) as run:
        comp = run.companions[0]
        valid = comp.wait_for("fish 2: position valid", 30.0)
        found = comp.wait_for("fish 2: this vehicle's clock is", 20.0)
        run.wait_all_reached()
        run.assert_arrived_without_collisions()
        out = run.output()
    assert log_time(found) - log_time(valid) <= DETECT_S, (valid, found)
    assert f"this vehicle's clock is +{OFFSET_S:.1f} s off the fleet's" in found, found
    assert "fish 1: this vehicle's clock" not in out and "fish 3: this vehicle's clock" not in out
    assert "fish 1: fish 2's clock disagrees with this fish's by +2." in out, out[-3000:]
    status = {f: [d for k, d in run.recorder.samples if k.endswith(f"/fish/{f}/status") and d.get("clock")]
              for f in (1, 2, 3)}
    last2 = status[2][-1]["clock"]
    assert last2["off"] and abs(last2["offset_s"] - OFFSET_S) < 0.3, last2
    for f in (1, 3):
        last = status[f][-1]["clock"]
        assert not last["off"] and list(last["disagree"]) == ["2"], last
