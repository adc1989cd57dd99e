"""Scenario files (sitl.scenario): what they hold, and errors that name file and field."""

from __future__ import annotations

import collections
import math
import textwrap
from pathlib import Path

import pytest
from procs import ROOT

from companion.config import ConfigError
from companion.grid import MOVES_8, load_map, step_allowed
from sitl.scenario import load_scenario

HEAD = """
[grid]
rows = 10
cols = 10
cell_m = 1.0
origin = [33.8103, -118.3939]
"""
FISH = """
[[fish]]
id = 1
start = [1, 1]
"""


def write(tmp_path: Path, body: str) -> Path:
    path = tmp_path / "s.toml"
    path.write_text(HEAD + textwrap.dedent(body), encoding="utf-8")
    return path


def reachable(blocked, start, goal) -> bool:
    """8-connected, no corner cutting (companion.grid.step_allowed)."""
    seen, queue = {start}, collections.deque([start])
    while queue:
        cell = queue.popleft()
        if cell == goal:
            return True
        for dr, dc in MOVES_8:
            nxt = (cell[0] + int(dr), cell[1] + int(dc))
            if nxt not in seen and step_allowed(blocked, cell, nxt):
                seen.add(nxt)
                queue.append(nxt)
    return False


def test_paper30_is_the_papers_setting_with_free_reachable_goals():
    s = load_scenario(ROOT / "config/scenarios/paper30.toml")
    assert s.grid.shape == (30, 30) and s.grid.cell_m == 1.0 and s.grid.depth_m == 2.0
    assert (s.chart == load_map(ROOT / "config/maps/paper30.map")).all()
    assert 0.18 <= s.chart.mean() <= 0.22
    assert [(f.id, f.start) for f in s.fish] == [(1, (0, 0)), (2, (0, 29)), (3, (29, 14))]
    goals = {1: (29, 29), 2: (29, 0), 3: (0, 15)}  # as in the scenario's comment
    for f in s.fish:
        for r, c in (f.start, goals[f.id]):
            assert not s.blocked[max(r - 2, 0) : r + 3, max(c - 2, 0) : c + 3].any()
        assert reachable(s.chart, f.start, goals[f.id]) and reachable(s.blocked, f.start, goals[f.id])
    assert s.uncharted.sum() == 4 and not (s.uncharted & s.chart).any()
    assert len(s.moving) == 1 and not any(s.blocked[10, 12:23])


def test_obstacles_combine_cells_rects_and_a_seeded_density_that_spares_the_starts(tmp_path):
    s = load_scenario(write(tmp_path, """
        [obstacles]
        cells = [[0, 9]]
        rects = [[5, 5, 6, 7]]
        density = 0.5
        seed = 3
    """ + FISH))
    assert s.chart[0, 9] and s.chart[5:7, 5:8].all()
    assert not s.chart[0:3, 0:3].any()
    again = load_scenario(write(tmp_path, """
        [obstacles]
        cells = [[0, 9]]
        rects = [[5, 5, 6, 7]]
        density = 0.5
        seed = 3
    """ + FISH))
    assert (again.chart == s.chart).all()


def test_defaults_for_fish_sonar_link_mission_and_sim(tmp_path):
    s = load_scenario(write(tmp_path, FISH))
    f = s.fish[0]
    assert (f.speed_mps, f.turn_rate_dps, f.heading_deg) == (0.8, 90.0, 0.0)
    assert (f.sonar.range_m, f.sonar.fov_deg, f.sonar.sectors, f.sonar.rate_hz) == (5.0, 120.0, 24, 5.0)
    assert (s.link.loss, s.link.latency_ms, s.link.silent) == (0.0, 0.0, ())
    assert (s.mission.request_int, s.mission.acceptance_radius_m) == (False, 0.25)
    assert (s.sim.ekf_origin_delay_s, s.sim.physics_hz, s.sim.log_hz) == (3.0, 20.0, 10.0)


@pytest.mark.parametrize(
    ("body", "where", "what"),
    [
        ("[[fish]]\nid = 1\nstart = [1, 12]\n", "fish[0].start", "off the 10 x 10 grid"),
        ("[[fish]]\nid = 1\nstart = [1, 1]\nspeed_mps = -1\n", "fish[0].speed_mps", "expected a number in"),
        ("[[fish]]\nid = 1\nstart = [1, 1]\nsonar = { sectors = 80 }\n", "fish[0].sonar.sectors", "[1, 72]"),
        ("[[fish]]\nid = 1\nstart = [1, 1]\nspede_mps = 1\n", "fish[0].spede_mps", "unknown field"),
        (FISH + FISH, "fish[1].id", "fish id 1 is used twice"),
        ("[obstacles]\ncells = [[1, 1]]\n" + FISH, "fish[0].start", "is an obstacle"),
        ("[[uncharted]]\ncells = [[1, 1]]\n" + FISH, "fish[0].start", "is an uncharted obstacle"),
        ("[obstacles]\nrects = [[5, 5, 4, 7]]\n" + FISH, "obstacles.rects[0]", "south-east"),
        ("[obstacles]\nmap = \"nowhere.map\"\n" + FISH, "obstacles.map", "does not exist"),
        ("[[moving]]\ncells = []\n" + FISH, "moving[0].cells", "at least one cell"),
        (FISH + "[link]\nloss = 1.5\n", "link.loss", "expected a number in"),
        (FISH + "[link]\nsilent = [[2, 1.0, 2.0]]\n", "link.silent[0]", "known fish"),
        (FISH + "[sim]\nekf_origin_delay_s = \"soon\"\n", "sim.ekf_origin_delay_s", "finite number"),
        ("", "fish", "at least one [[fish]]"),
    ],
)
def test_a_bad_field_is_a_config_error_naming_file_and_field(tmp_path, body, where, what):
    with pytest.raises(ConfigError) as err:
        load_scenario(write(tmp_path, body))
    message = str(err.value)
    assert message.startswith(f"{tmp_path / 's.toml'}: {where}: ") and what in message


def test_a_map_of_the_wrong_size_and_a_missing_grid_are_named(tmp_path):
    (tmp_path / "small.map").write_text("type octile\nheight 2\nwidth 2\nmap\n..\n..\n")
    with pytest.raises(ConfigError, match=r"s\.toml: obstacles\.map: .*is 2 x 2, the grid 10 x 10"):
        load_scenario(write(tmp_path, "[obstacles]\nmap = \"small.map\"\n" + FISH))
    bare = tmp_path / "bare.toml"
    bare.write_text(textwrap.dedent(FISH))
    with pytest.raises(ConfigError, match=r"bare\.toml: grid: required field is missing"):
        load_scenario(bare)


def test_silent_windows_are_half_open_in_sim_time(tmp_path):
    s = load_scenario(write(tmp_path, FISH + "[link]\nsilent = [[1, 2.0, 4.5]]\n"))
    assert [s.link.silent_at(1, t) for t in (1.9, 2.0, 4.4, 4.5)] == [False, True, True, False]
    assert not s.link.silent_at(2, 3.0) and math.isclose(s.link.silent[0][2], 4.5)
