"""Mission files out: the QGroundControl plan-file fields shoal writes, and `shoal monitor --export`."""

import json

from companion.charts import read_areas
from companion.mavlink import mavlink
from companion.mavlink.mission import waypoint_items
from companion.missionfile import export_plans, qgc_plan, waypoints_text, write_mission_files

ITEMS = waypoint_items([(33.81, -118.39), (33.8105, -118.3895, 3.0)], home=(33.8, -118.4), depth_m=2.0)


def test_a_plan_file_has_the_fields_qgroundcontrol_documents(tmp_path):
    path = tmp_path / "route.plan"
    write_mission_files(ITEMS, qgc_path=path)
    plan = json.loads(path.read_text())
    # top level: fileType "Plan", version 1, groundStation, mission, geoFence, rallyPoints
    assert (plan["fileType"], plan["version"], type(plan["groundStation"])) == ("Plan", 1, str)
    mission = plan["mission"]
    assert mission["version"] == 2
    assert (mission["firmwareType"], mission["vehicleType"]) == (mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                                                 mavlink.MAV_TYPE_SUBMARINE)  # 3, 12
    assert all(isinstance(mission[k], float) for k in ("cruiseSpeed", "hoverSpeed"))
    assert mission["plannedHomePosition"] == [33.8, -118.4, 0.0]
    # SimpleItem: the fields of MISSION_ITEM, params = param1..4, x (lat), y (lon), z
    assert mission["items"] == [
        {"type": "SimpleItem", "autoContinue": True, "command": 16, "doJumpId": 1, "frame": 3,
         "params": [0.0, 0.0, 0.0, 0.0, 33.81, -118.39, -2.0]},
        {"type": "SimpleItem", "autoContinue": True, "command": 16, "doJumpId": 2, "frame": 3,
         "params": [0.0, 0.0, 0.0, 0.0, 33.8105, -118.3895, -3.0]}]
    assert plan["geoFence"] == {"version": 2, "polygons": [], "circles": []}
    assert plan["rallyPoints"] == {"version": 2, "points": []}
    assert read_areas(path) == []  # and shoal reads it back as a chart with no areas


def test_waypoints_positions_read_back_exactly_whether_truncated_or_rounded():
    lines = waypoints_text(ITEMS).splitlines()
    assert lines[0] == "QGC WPL 110" and len(lines) == 1 + len(ITEMS)
    for line, item in zip(lines[1:], ITEMS):
        fields = line.split("\t")
        assert len(fields) == 12
        lat, lon = float(fields[8]), float(fields[9])
        assert int(lat * 1e7) == round(lat * 1e7) == item.x  # MAVProxy truncates, others round
        assert int(lon * 1e7) == round(lon * 1e7) == item.y


def test_monitor_export_writes_each_new_plan_once(tmp_path):
    plan = {"fish": 3, "seq": 7, "waypoints": [{"lat": 33.8, "lon": -118.4, "depth": 2.0, "row": 0, "col": 0},
                                               {"lat": 33.81, "lon": -118.39, "depth": 2.0, "row": 5, "col": 5}]}
    still = {"fish": 4, "seq": 2, "waypoints": []}  # holding: nothing to swim
    written: dict[int, int] = {}
    export_plans({3: plan, 4: still}, tmp_path / "out", written)
    assert written == {3: 7} and sorted(p.name for p in (tmp_path / "out").iterdir()) == ["fish-3.plan",
                                                                                        "fish-3.waypoints"]
    items = json.loads((tmp_path / "out" / "fish-3.plan").read_text())["mission"]["items"]
    assert [it["params"][4:7] for it in items] == [[33.8, -118.4, -2.0], [33.81, -118.39, -2.0]]
    (tmp_path / "out" / "fish-3.plan").unlink()
    export_plans({3: plan}, tmp_path / "out", written)  # the same seq: not written again
    assert not (tmp_path / "out" / "fish-3.plan").exists()
    assert qgc_plan(ITEMS)["mission"]["items"][0]["doJumpId"] == 1
