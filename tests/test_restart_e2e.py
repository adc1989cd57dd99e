"""Companion restart mid-mission (issue #7 item 4): the new process resumes the vehicle's mission, uploads nothing."""

from __future__ import annotations

import json
import os
import signal

import pytest

from procs import Proc, free_port_base, python_module
from test_companion_e2e import READY_S, fleet_toml, scenario_toml

pytestmark = pytest.mark.slow


def test_a_restarted_companion_resumes_the_mission_without_uploading(tmp_path):
    rows, cols = 12, 30
    base = free_port_base(1)
    (tmp_path / "scenario.toml").write_text(scenario_toml(rows, cols, [(1, (6, 0), 90.0)]))
    fleet = fleet_toml(rows, cols, [(1, (6, 29))], base)
    (tmp_path / "fleet.toml").write_text(fleet)
    summary = tmp_path / "summary.json"
    sitl = Proc(python_module("sitl", "--scenario", str(tmp_path / "scenario.toml"), "--speedup", "4",
                              "--base-port", str(base), "--summary", str(summary)), name="sitl")
    first = second = None
    try:
        sitl.wait_for("shoal-sitl ready", READY_S)
        first = Proc(python_module("companion", "--config", str(tmp_path / "fleet.toml")), name="companion-1")
        first.wait_for("fish 1: uploaded", READY_S)
        running = first.wait_for("fish 1: running (plan ", 10.0)
        first_seq = int(running.split("(plan ")[1].split(":")[0])
        # crash the companion while the fish swims (no clean shutdown: SIGKILL)
        os.killpg(first.popen.pid, signal.SIGKILL)
        first.popen.wait(10)
        second = Proc(python_module("companion", "--config", str(tmp_path / "fleet.toml")), name="companion-2")
        line = second.wait_for("fish 1: running (resumed the vehicle's mission", READY_S)
        second.wait_for("fish 1: reached", 60.0)
        out = second.output()
        assert "fish 1: uploaded" not in out, out  # nothing re-uploaded: the route on the vehicle still holds
        assert "replan: start" not in out, out
        seq = int(line.split("plan ")[1].split(",")[0])
        assert seq > first_seq  # above the crashed process's plans: other fish accept it
    finally:
        for p in (second, first):
            if p is not None:
                p.stop()
        sitl.stop()
    truth = json.loads(summary.read_text())
    assert truth["collisions"] == 0
    assert truth["fish"]["1"]["final_cell"] == [6, 29]
