"""Fences and mission files end to end: the emulator, the companion and the real ``mavproxy.py`` as processes.

* MAVProxy's ``fence`` module uploads an exclusion square across fish 1's
  straight route while the companion runs: the fish replans round it and
  arrives, the emulator's ground truth never has it in a covered cell, and
  MAVProxy downloads the fence back unchanged after the companion's own
  mission uploads.
* A chart given as a QGroundControl ``.plan`` (polygon and circle, inclusion
  and exclusion) and a fence preloaded from GeoJSON (``[[fish]] fence``): both
  fish arrive without entering a cell either blocks.
* ``shoal plan --waypoints`` -> MAVProxy ``wp load`` -> the emulator's mission
  downloads back equal, item for item, to what the companion would upload.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from e2e import PAIR_SPEEDUP, PLANNER
from procs import free_port, free_port_base, launch, python_module

from companion.areas import Area, rasterise
from companion.charts import load_chart
from companion.fence import fence_items
from companion.grid import GridSpec
from companion.launch import ORIGIN, fleet_toml, scenario_toml
from companion.mavlink.link import VehicleLink
from companion.mavlink.mission import waypoint_items
from companion.missionfile import waypoints_text

MAVPROXY = Path(python_module("x")[0]).parent / "mavproxy.py"  # installed next to this interpreter by .[test]
pytestmark = [pytest.mark.slow, pytest.mark.skipif(not MAVPROXY.exists(),
                                                   reason="mavproxy.py is not installed (pip install .[test])")]
MAVPROXY_READY_S = 30.0


def spec(rows: int, cols: int) -> GridSpec:
    return GridSpec(rows, cols, 1.0, *ORIGIN)


def latlon(g: GridSpec, rc) -> tuple[float, float]:
    return g.ne_to_latlon(-rc[0] * g.cell_m, rc[1] * g.cell_m)


def mavproxy(procs, port: int, command: str, done: str, name: str, count: int = 1):
    """``mavproxy.py`` on the fish's port running ``command``; wait for ``count`` lines with ``done``, then stop it."""
    child = procs.start(name, [str(MAVPROXY), "--master", f"tcp:127.0.0.1:{port}", "--target-system", "1",
                               "--target-component", "1", "--non-interactive", "--no-state",
                               "--default-modules", "fence,wp", "--cmd", command])
    child.wait_count(done, count, MAVPROXY_READY_S)
    lines = list(child.lines)
    child.stop()
    return lines


def truth_cells(tmp_path: Path, fish: int) -> set[tuple[int, int]]:
    out = set()
    for line in (tmp_path / "truth.jsonl").read_text().splitlines():
        rec = json.loads(line)
        if rec.get("fish") == fish and "row" in rec:
            out.add((rec["row"], rec["col"]))
    return out


def fleet_text(fleet: str, rows: int, cols: int, goals, base: int, chart: Path | None = None) -> str:
    text = fleet_toml(fleet, rows, cols, goals, base, f"tcp/127.0.0.1:{free_port()}", chart=chart, planner=PLANNER)
    return text + "\n[companion]\nfence_poll_s = 1.0\n"


# a square across row 3 from grid point (1, 9) to (6, 12): rows 1..5, columns 9..11, drawn on grid lines
FENCE_CELLS = {(r, c) for r in range(1, 6) for c in range(9, 12)}


def test_a_fence_uploaded_by_mavproxy_is_planned_round_and_left_intact(tmp_path):
    rows, cols, speedup = 8, 18, 2
    g = spec(rows, cols)
    square = Area.polygon([latlon(g, p) for p in [(1, 9), (1, 12), (6, 12), (6, 9)]], inclusion=False)
    assert {tuple(map(int, rc)) for rc in zip(*rasterise([square], g).nonzero())} == FENCE_CELLS
    items = fence_items([square])
    (tmp_path / "fence.txt").write_text(waypoints_text(items))
    (tmp_path / "scenario.toml").write_text(scenario_toml(rows, cols, [(1, (3, 0), 90.0)]))
    base = free_port_base(1)
    (tmp_path / "fleet.toml").write_text(fleet_text(f"fence{base}", rows, cols, [(1, (3, 17))], base))
    summary = tmp_path / "summary.json"
    with launch() as procs:
        sitl = procs.emulator(tmp_path / "scenario.toml", speedup=speedup, base_port=base, summary=summary,
                              truth_log=tmp_path / "truth.jsonl", name="sitl")
        comp = procs.companion(tmp_path / "fleet.toml")
        comp.wait_for("running (plan", 60.0)
        lines = mavproxy(procs, base, f"fence load {tmp_path / 'fence.txt'}", "Got MISSION_ACK: TYPE_FENCE: ACCEPTED",
                         "mavproxy-load")
        assert "Sent all 4 fence items" in "\n".join(lines)
        comp.wait_for("fence of 4 items: exclusion polygon of 4 vertices; 15 cells charted", 30.0)
        comp.wait_for("reached goal [3, 17]", 90.0)
        listed = mavproxy(procs, base, "fence list", "p1=4.0 p2=0.0 p3=0.0 p4=0.0 cur=0 auto=0", "mavproxy-list", 4)
        assert comp.stop() == 0
        assert sitl.stop() == 0
    log = comp.output()
    (tmp_path / "companion.log").write_text(log)  # kept with the test's tmp_path, for a failure's post-mortem
    fence_at = log.index("fence of 4 items")
    assert "replan: " in log[fence_at:] and "uploaded" in log[fence_at:]  # the companion uploaded after the fence
    truth = json.loads(summary.read_text())["fish"]["1"]
    assert tuple(truth["final_cell"]) == (3, 17)
    assert not truth_cells(tmp_path, 1) & FENCE_CELLS
    # MAVProxy prints lat/lon to 1e-7 degree: the vehicle holds exactly what it was given
    held = [(int(m[1]), round(float(m[2]) * 1e7), round(float(m[3]) * 1e7), float(m[4]))
            for m in re.finditer(r"^(\d+) 0 (-?[\d.]+) (-?[\d.]+) [\d.]+ p1=([\d.]+)", "\n".join(listed), re.M)]
    assert held == [(i.command, i.x, i.y, i.param1) for i in items]


def test_a_plan_chart_and_a_preloaded_geojson_fence_keep_both_fish_out(tmp_path):
    rows, cols = 10, 16
    g = spec(rows, cols)
    plan = {"fileType": "Plan", "version": 1, "mission": {}, "geoFence": {"version": 2, "polygons": [
        # operating area: everything but row 9 (its cells are only partly inside)
        {"inclusion": True, "polygon": [latlon(g, p) for p in [(0, 0), (0, 16), (8.5, 16), (8.5, 0)]]},
        # a wall across fish 1's row 1 at columns 6..7, rows 0..3
        {"inclusion": False, "polygon": [latlon(g, p) for p in [(0, 6), (0, 8), (4, 8), (4, 6)]]}],
        "circles": [{"inclusion": False, "circle": {"center": latlon(g, (6.5, 10.5)), "radius": 0.8}}]}}
    (tmp_path / "chart.plan").write_text(json.dumps(plan))
    rock = [[list(reversed(latlon(g, p))) for p in [(5, 3), (5, 5), (8, 5), (8, 3), (5, 3)]]]
    (tmp_path / "fence.geojson").write_text(json.dumps({"type": "FeatureCollection", "features": [
        {"type": "Feature", "properties": {}, "geometry": {"type": "Polygon", "coordinates": rock}}]}))
    scenario = scenario_toml(rows, cols, [(1, (1, 0), 90.0), (2, (7, 0), 90.0)])
    scenario = scenario.replace("id = 2\n", 'id = 2\nfence = "fence.geojson"\n')
    charted = {(int(r), int(c)) for r, c in zip(*load_chart(tmp_path / "chart.plan", g).nonzero())}
    assert {(9, c) for c in range(cols)} | {(r, c) for r in range(4) for c in (6, 7)} <= charted
    assert {(6, 10)} < charted - {(9, c) for c in range(cols)} - {(r, c) for r in range(4) for c in (6, 7)}
    fenced = {(r, c) for r in range(5, 8) for c in (3, 4)}
    (tmp_path / "scenario.toml").write_text(scenario)
    base = free_port_base(2)
    (tmp_path / "fleet.toml").write_text(fleet_text(f"chart{base}", rows, cols, [(1, (1, 15)), (2, (7, 15))], base,
                                                    tmp_path / "chart.plan"))
    summary = tmp_path / "summary.json"
    with launch() as procs:
        sitl = procs.emulator(tmp_path / "scenario.toml", speedup=PAIR_SPEEDUP, base_port=base, summary=summary,
                              truth_log=tmp_path / "truth.jsonl", name="sitl")
        comp = procs.companion(tmp_path / "fleet.toml")
        comp.wait_for("fish 2: fence of 4 items: exclusion polygon of 4 vertices; 6 cells charted", 60.0)
        comp.wait_count("reached goal", 2, 90.0)
        assert comp.stop() == 0 and sitl.stop() == 0
    truth = json.loads(summary.read_text())
    assert truth["collisions"] == 0
    assert {f: tuple(s["final_cell"]) for f, s in truth["fish"].items()} == {"1": (1, 15), "2": (7, 15)}
    assert not truth_cells(tmp_path, 1) & charted
    assert not truth_cells(tmp_path, 2) & (charted | fenced)


def test_a_waypoints_file_from_shoal_plan_loads_into_the_vehicle_with_mavproxy(tmp_path):
    rows, cols = 6, 10
    g = spec(rows, cols)
    (tmp_path / "scenario.toml").write_text(scenario_toml(rows, cols, [(1, (1, 1), 90.0)]))
    base = free_port_base(1)
    (tmp_path / "fleet.toml").write_text(fleet_text(f"wp{base}", rows, cols, [(1, (4, 8))], base))
    (tmp_path / "wall.map").write_text("type octile\nheight 6\nwidth 10\nmap\n" + "\n".join(
        "".join("@" if (c == 5 and r < 4) else "." for c in range(10)) for r in range(6)) + "\n")
    with launch() as procs:
        run = procs.start("shoal-plan", python_module(
            "companion.cli", "plan", "--config", str(tmp_path / "fleet.toml"), "--fish", "1", "--map",
            str(tmp_path / "wall.map"), "--start", "1,1", "--algorithm", "astar", "--json",
            "--waypoints", str(tmp_path / "route.waypoints"), "--qgc", str(tmp_path / "route.plan")))
        assert run.popen.wait(60) == 0, run.output()
        out = json.loads(run.output().splitlines()[-1])
        sitl = procs.emulator(tmp_path / "scenario.toml", base_port=base, name="sitl")
        mavproxy(procs, base, f"wp load {tmp_path / 'route.waypoints'}", "Got MISSION_ACK: TYPE_MISSION: ACCEPTED",
                 "mavproxy-wp")
        with VehicleLink(f"tcp:127.0.0.1:{base}", 1) as link:
            link.wait_heartbeat(10.0)
            held = link.download_mission(10.0)
        assert sitl.stop() == 0
    expected = waypoint_items([g.cell_latlon(tuple(w)) for w in out["waypoints"]], g.cell_latlon((1, 1)), g.depth_m)
    assert len(out["waypoints"]) >= 3  # round the wall: more than a straight line
    assert len(held) == len(expected) and all(a.matches(b) for a, b in zip(expected[1:], held[1:]))
    qgc = json.loads((tmp_path / "route.plan").read_text())
    assert [it["params"][4:6] for it in qgc["mission"]["items"]] == [[e.lat, e.lon] for e in expected[1:]]
