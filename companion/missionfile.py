"""Plans out as ground-station mission files: QGroundControl ``.plan`` and ``QGC WPL 110`` (MAVProxy's ``wp load``).

Both are written from the same `MissionItem` list the companion uploads
(`companion.mavlink.mission.waypoint_items`: a home placeholder at seq 0, then
MAV_CMD_NAV_WAYPOINT items at ``z = -depth``), so what a ground station loads
from a file is what the companion would have sent:

* frames are written by their non-INT numbers (3 for 6: MAV_FRAME_GLOBAL_RELATIVE_ALT),
  the numbers both file formats use; QGroundControl and MAVProxy send them in
  MISSION_ITEM_INT, and ArduSub treats both numbers alike;
* a ``.plan`` holds the waypoints from seq 1 in ``mission.items`` (``SimpleItem``:
  ``command``, ``frame``, ``params`` = param1..4, lat, lon, alt, ``autoContinue``,
  ``doJumpId``) and the placeholder as ``plannedHomePosition``; its ``geoFence``
  and ``rallyPoints`` are empty;
* a ``.waypoints`` file holds every item, seq 0 first. Latitudes and longitudes
  are written a quarter of 1e-7 degree (3 mm) away from zero from the integer
  the companion uploads, so that a reader that truncates to 1e-7 degree
  (MAVProxy's ``int(x * 1e7)``) and one that rounds both get that integer back.

`export_plans` writes ``fish-<id>.plan`` and ``fish-<id>.waypoints`` for the
``shoal.plan/1`` payloads `shoal monitor --export` has heard.

Examples
--------
>>> items = waypoint_items([(33.81, -118.39)], home=(33.8, -118.4), depth_m=2.0)
>>> print(waypoints_text(items), end="")  # doctest: +NORMALIZE_WHITESPACE
QGC WPL 110
0 1 0 16 0 0 0 0 33.8000000250 -118.4000000250 0 1
1 0 3 16 0 0 0 0 33.8100000250 -118.3900000250 -2 1
>>> plan = qgc_plan(items)
>>> plan["fileType"], plan["mission"]["plannedHomePosition"], plan["mission"]["items"][0]["params"]
('Plan', [33.8, -118.4, 0.0], [0.0, 0.0, 0.0, 0.0, 33.81, -118.39, -2.0])
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from pathlib import Path

from companion.mavlink import mavlink
from companion.mavlink.mission import MissionItem, waypoint_items

log = logging.getLogger(__name__)

FILE_FRAME = {
    mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT: mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
    mavlink.MAV_FRAME_GLOBAL_INT: mavlink.MAV_FRAME_GLOBAL,
    mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT: mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT,
}
"""The frame number a mission file carries for each INT frame."""
WPL_HEADER = "QGC WPL 110"
CRUISE_SPEED_MPS = 0.8  # ArduSub's mission speed; the .plan's cruiseSpeed and hoverSpeed


def _file_frame(item: MissionItem) -> int:
    return FILE_FRAME.get(item.frame, item.frame)


def _num(value: float) -> str:
    """A float32 field as the shortest text that reads back to it (``"0"``, ``"-2"``, ``"1.5"``)."""
    return f"{value:.9g}"


def _degrees(e7: int) -> str:
    """Degrees * 1e7 as text that truncating and rounding readers both turn back into ``e7``."""
    return f"{(e7 + (0.25 if e7 >= 0 else -0.25)) / 1e7:.10f}"


def waypoints_text(items: Sequence[MissionItem]) -> str:
    """The ``QGC WPL 110`` text of a mission (seq 0, the home placeholder, first), tab separated."""
    lines = [WPL_HEADER]
    for seq, it in enumerate(items):
        fields = [seq, int(seq == 0), _file_frame(it), it.command, _num(it.param1), _num(it.param2),
                  _num(it.param3), _num(it.param4), _degrees(it.x), _degrees(it.y), _num(it.z), it.autocontinue]
        lines.append("\t".join(map(str, fields)))
    return "\n".join(lines) + "\n"


def qgc_plan(items: Sequence[MissionItem], cruise_speed_mps: float = CRUISE_SPEED_MPS) -> dict:
    """The QGroundControl plan (a JSON object) of a mission whose item 0 is the home placeholder."""
    home, *waypoints = items
    return {
        "fileType": "Plan",
        "version": 1,
        "groundStation": "shoal",
        "mission": {
            "version": 2,
            "firmwareType": mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
            "vehicleType": mavlink.MAV_TYPE_SUBMARINE,
            "cruiseSpeed": cruise_speed_mps,
            "hoverSpeed": cruise_speed_mps,
            "plannedHomePosition": [home.lat, home.lon, home.z],
            "items": [_simple_item(it, k + 1) for k, it in enumerate(waypoints)],
        },
        "geoFence": {"version": 2, "polygons": [], "circles": []},
        "rallyPoints": {"version": 2, "points": []},
    }


def _simple_item(it: MissionItem, jump_id: int) -> dict:
    return {
        "type": "SimpleItem",
        "autoContinue": bool(it.autocontinue),
        "command": it.command,
        "doJumpId": jump_id,
        "frame": _file_frame(it),
        "params": [it.param1, it.param2, it.param3, it.param4, it.lat, it.lon, it.z],
    }


def write_mission_files(items: Sequence[MissionItem], qgc_path=None, waypoints_path=None) -> list[Path]:
    """Write the mission as a ``.plan`` and/or a ``.waypoints`` file; the paths written.

    Raises
    ------
    OSError
        If a file cannot be written.
    """
    written = []
    if qgc_path is not None:
        Path(qgc_path).write_text(json.dumps(qgc_plan(items), indent=2) + "\n", encoding="utf-8")
        written.append(Path(qgc_path))
    if waypoints_path is not None:
        Path(waypoints_path).write_text(waypoints_text(items), encoding="utf-8")
        written.append(Path(waypoints_path))
    return written


def plan_payload_items(plan: dict) -> list[MissionItem]:
    """The mission of a ``shoal.plan/1`` payload: its waypoints, the first one also as the home placeholder
    (ArduSub writes its own home there; the payload does not carry the vehicle's)."""
    points = [(w["lat"], w["lon"], w["depth"]) for w in plan["waypoints"]]
    return waypoint_items(points, home=points[0][:2], depth_m=points[0][2])


def export_plans(plans: dict[int, dict], out_dir, written: dict[int, int]) -> None:
    """Write ``fish-<id>.plan`` and ``.waypoints`` into ``out_dir`` for each plan whose seq is not in ``written``.

    ``written`` (fish -> seq) is updated; plans without waypoints (holding, reached) are skipped,
    and a file that cannot be written is logged, not fatal.
    """
    out = Path(out_dir)
    for fish, plan in sorted(plans.items()):
        if not plan.get("waypoints") or written.get(fish) == plan.get("seq"):
            continue
        try:
            out.mkdir(parents=True, exist_ok=True)
            write_mission_files(plan_payload_items(plan), out / f"fish-{fish}.plan", out / f"fish-{fish}.waypoints")
        except (OSError, KeyError, TypeError, ValueError) as exc:
            log.warning("cannot export the plan of fish %s to %s: %s", fish, out, exc)
            continue
        written[fish] = plan.get("seq")
