"""Every invalid fleet-config or scenario field: exit code 2, one line naming file and field, no traceback."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
MAP = ROOT / "config" / "maps" / "paper30.map"

FLEET = f"""
fleet = "t"
[grid]
rows = 30
cols = 30
cell_m = 1.0
origin = [33.8103, -118.3939]
chart = "{MAP}"
[zenoh]
listen = ["tcp/127.0.0.1:0"]
[[fish]]
id = 1
connection = "tcp:127.0.0.1:9"
goal = [29, 29]
"""

# (name, text to replace, replacement, field the message must name)
FLEET_CASES = [
    ("client mode with no router", 'listen = ["tcp/127.0.0.1:0"]', 'mode = "client"\nlisten = []', "zenoh.connect"),
    ("rows not an integer", "rows = 30", 'rows = "thirty"', "grid.rows"),
    ("rows out of range", "rows = 30", "rows = -3", "grid.rows"),
    ("origin off the globe", "origin = [33.8103, -118.3939]", "origin = [95.0, 0.0]", "grid.origin"),
    ("missing origin", "origin = [33.8103, -118.3939]", "", "grid.origin"),
    ("chart missing", f'chart = "{MAP}"', 'chart = "nowhere.map"', "grid.chart"),
    ("chart wrong size", "rows = 30", "rows = 20", "grid.chart"),
    ("goal off the grid", "goal = [29, 29]", "goal = [29, 40]", "fish[0].goal"),
    ("goal malformed", "goal = [29, 29]", 'goal = "29,29"', "fish[0].goal"),
    ("fish id twice", "goal = [29, 29]\n", "goal = [29, 29]\n[[fish]]\nid = 1\nconnection = \"tcp:x:1\"\ngoal = [1, 1]\n", "fish[1].id"),
    ("no fish", "[[fish]]\nid = 1\nconnection = \"tcp:127.0.0.1:9\"\ngoal = [29, 29]\n", "", "fish"),
    ("bad endpoint", 'listen = ["tcp/127.0.0.1:0"]', 'listen = ["127.0.0.1"]', "zenoh.listen[0]"),
    ("endpoint zenoh cannot open", 'listen = ["tcp/127.0.0.1:0"]', 'listen = ["tcp/no-such-host.invalid:7447"]', "zenoh"),
    ("bad zenoh mode", "[zenoh]", '[zenoh]\nmode = "bridge"', "zenoh.mode"),
    ("bad plan encoding", "[zenoh]", '[zenoh]\nplan_encoding = "cbor"', "zenoh.plan_encoding"),
    ("bad planner value", "[zenoh]", "[planner]\nants = 0\n[zenoh]", "planner.ants"),
    ("bad heuristic", "[zenoh]", '[planner]\nheuristic = "magic"\n[zenoh]', "planner.heuristic"),
    ("negative patience", "[zenoh]", "[planner]\npatience = -2\n[zenoh]", "planner.patience"),
    ("negative margin", "[zenoh]", "[companion]\nsafety_margin_s = -1\n[zenoh]", "companion.safety_margin_s"),
    ("not TOML", "fleet = \"t\"", "fleet = ", "not valid TOML"),
]

SCENARIO = """
[grid]
rows = 10
cols = 10
cell_m = 1.0
origin = [33.8103, -118.3939]
[[fish]]
id = 1
start = [0, 0]
"""

SCENARIO_CASES = [
    ("start off the grid", "start = [0, 0]", "start = [0, 12]", "fish[0].start"),
    ("speed not a number", "start = [0, 0]", 'start = [0, 0]\nspeed_mps = "fast"', "fish[0].speed_mps"),
    ("loss above 1", "[[fish]]", "[link]\nloss = 1.5\n[[fish]]", "link.loss"),
    ("moving without cells", "[[fish]]", "[[moving]]\nspeed_mps = 0.3\n[[fish]]", "moving[0].cells"),
    ("cell_m zero", "cell_m = 1.0", "cell_m = 0.0", "grid.cell_m"),
    ("missing rows", "rows = 10", "", "grid.rows"),
]


def _run(module: str, flag: str, path: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", module, flag, str(path)], cwd=ROOT, capture_output=True,
                          text=True, timeout=60)


def _check(proc: subprocess.CompletedProcess, path: Path, field: str) -> None:
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2, (proc.returncode, proc.stdout[-2000:], proc.stderr[-2000:])
    assert "Traceback" not in proc.stderr + proc.stdout
    assert len(lines) == 1, proc.stderr
    assert str(path) in lines[0] and field in lines[0], lines[0]


@pytest.mark.parametrize("name, old, new, field", FLEET_CASES, ids=[c[0] for c in FLEET_CASES])
def test_invalid_fleet_config_fields_exit_2_naming_file_and_field(tmp_path, name, old, new, field):
    assert old in FLEET
    path = tmp_path / "fleet.toml"
    path.write_text(FLEET.replace(old, new, 1), encoding="utf-8")
    _check(_run("companion", "--config", path), path, field)


def test_an_unknown_fish_id_for_fish_names_it(tmp_path):
    path = tmp_path / "fleet.toml"
    path.write_text(FLEET, encoding="utf-8")
    proc = subprocess.run([sys.executable, "-m", "companion", "--config", str(path), "--fish", "7"], cwd=ROOT,
                          capture_output=True, text=True, timeout=60)
    _check(proc, path, "--fish [7]")


@pytest.mark.parametrize("name, old, new, field", SCENARIO_CASES, ids=[c[0] for c in SCENARIO_CASES])
def test_invalid_scenario_fields_exit_2_naming_file_and_field(tmp_path, name, old, new, field):
    assert old in SCENARIO
    path = tmp_path / "scenario.toml"
    path.write_text(SCENARIO.replace(old, new, 1), encoding="utf-8")
    _check(_run("sitl", "--scenario", path), path, field)
