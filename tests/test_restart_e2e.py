"""Companion restart mid-mission: the new process resumes the vehicle's mission and uploads nothing."""

from __future__ import annotations

import json

import pytest
from e2e import pair_fleet_toml
from procs import free_port_base, launch

from companion.launch import scenario_toml

pytestmark = pytest.mark.slow


def test_a_restarted_companion_resumes_the_mission_without_uploading(tmp_path):
    rows, cols = 12, 30
    base = free_port_base(1)
    (tmp_path / "scenario.toml").write_text(scenario_toml(rows, cols, [(1, (6, 0), 90.0)]))
    (tmp_path / "fleet.toml").write_text(pair_fleet_toml(rows, cols, [(1, (6, 29))], base))
    summary = tmp_path / "summary.json"
    with launch() as procs:
        procs.emulator(tmp_path / "scenario.toml", speedup=4, base_port=base, summary=summary, name="sitl")
        first = procs.companion(tmp_path / "fleet.toml", name="companion-1", ready="fish 1: uploaded")
        running = first.wait_for("fish 1: running (plan ", 10.0)
        first_seq = int(running.split("(plan ")[1].split(":")[0])
        # crash the companion while the fish swims (no clean shutdown: SIGKILL)
        first.kill()
        second = procs.companion(tmp_path / "fleet.toml", name="companion-2", ready=None)
        line = second.wait_for("fish 1: running (resumed the vehicle's mission")
        second.wait_for("fish 1: reached", 60.0)
        out = second.output()
        assert "fish 1: uploaded" not in out, out  # nothing re-uploaded: the route on the vehicle still holds
        assert "replan: start" not in out, out
        seq = int(line.split("plan ")[1].split(",")[0])
        assert seq > first_seq  # above the crashed process's plans: other fish accept it
    truth = json.loads(summary.read_text())
    assert truth["collisions"] == 0
    assert truth["fish"]["1"]["final_cell"] == [6, 29]
