"""The emulated vehicle's geofence: `MissionServer` for ``MAV_MISSION_TYPE_FENCE``, kept apart from the mission.

Like ArduSub (4.7 SITL, seen on this kind of machine), the fence is uploaded,
downloaded and cleared with the mission protocol and ``mission_type`` 1:
items are asked for with the legacy MISSION_REQUEST unless ``request_int``,
lat/lon travel as x/y * 1e7 and a download reports frame 0 (MAV_FRAME_GLOBAL).
Unlike the mission there is no home item: the fence is its items, all of them.

Each item must be a fence command (`companion.fence`) in a global frame with a
position on the globe; a complete upload is checked as a whole (polygon vertex
counts, at least 3 vertices, positive radii, `companion.fence.fence_areas`)
and refused with MAV_MISSION_ERROR if it does not describe areas, leaving the
fence it had, as ArduPilot keeps its stored fence when a new one fails to validate.
The emulator does not enforce the fence on the fish: it is the companion's to plan round.

Examples
--------
>>> srv = FenceServer(1, 1, area=None)
>>> count = mavlink.MAVLink_mission_count_message(1, 1, 3, mavlink.MAV_MISSION_TYPE_FENCE)
>>> reply = srv.handle(7, count, now_s=0.0).replies[0].msg
>>> reply.get_type(), reply.mission_type, srv.items
('MISSION_REQUEST', 1, ())
"""

from __future__ import annotations

import math

from companion.fence import CIRCLE, FENCE_TYPE, POLYGON_VERTEX, RETURN_POINT, FenceError, fence_areas
from companion.mavlink import mavlink
from companion.mavlink.mission import MissionItem
from sitl.missions import REPORTED_FRAME, UPLOAD_TIMEOUT_S, MissionServer

FENCE_COMMANDS = frozenset(POLYGON_VERTEX) | frozenset(CIRCLE) | {RETURN_POINT}
FENCE_FRAMES = frozenset({mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_INT})


class FenceServer(MissionServer):
    """The fence store of one vehicle (see the module docstring); ``area`` is not used: fences may lie anywhere."""

    mission_type = FENCE_TYPE

    def __init__(self, sysid: int, compid: int, area=None, request_int: bool = False, max_items: int = 100,
                 upload_timeout_s: float = UPLOAD_TIMEOUT_S, items: tuple[MissionItem, ...] = ()):
        super().__init__(sysid, compid, None, area, request_int, max_items, upload_timeout_s)
        self.items = tuple(items)
        self.current_seq = -1  # a fence has no current item: every item downloads with current 0

    def _check(self, msg) -> tuple[int, MissionItem | None]:
        if msg.frame not in FENCE_FRAMES:
            return mavlink.MAV_MISSION_UNSUPPORTED_FRAME, None
        if msg.command not in FENCE_COMMANDS:
            return mavlink.MAV_MISSION_UNSUPPORTED, None
        scale = 1e7 if msg.get_type() == "MISSION_ITEM_INT" else 1.0
        lat, lon = msg.x / scale, msg.y / scale
        if not math.isfinite(lat) or not -90.0 <= lat <= 90.0:
            return mavlink.MAV_MISSION_INVALID_PARAM5_X, None
        if not math.isfinite(lon) or not -180.0 <= lon <= 180.0:
            return mavlink.MAV_MISSION_INVALID_PARAM6_Y, None
        if not math.isfinite(msg.param1):
            return mavlink.MAV_MISSION_INVALID_PARAM1, None
        return mavlink.MAV_MISSION_ACCEPTED, MissionItem(
            frame=REPORTED_FRAME.get(msg.frame, msg.frame), command=msg.command, x=round(lat * 1e7),
            y=round(lon * 1e7), z=msg.z if math.isfinite(msg.z) else 0.0, param1=msg.param1,
            autocontinue=msg.autocontinue)

    def _accepted(self, staged: tuple[MissionItem, ...]) -> tuple[MissionItem, ...] | int:
        try:
            fence_areas(staged)
        except FenceError:
            return mavlink.MAV_MISSION_ERROR
        return staged

    def _kept(self) -> tuple[MissionItem, ...]:
        return ()
