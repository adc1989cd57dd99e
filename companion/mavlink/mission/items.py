"""Mission items as MISSION_ITEM_INT carries them, and the waypoint missions shoal sends ArduSub."""

from __future__ import annotations

import math
import struct
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

from companion.mavlink import SUPPORTED_MISSION_FRAMES, mavlink, same_frame
from companion.mavlink.mission.protocol import MISSION_TYPE


def _f32(value: float) -> float:
    """``value`` rounded to float32, as it travels in a MAVLink float field."""
    return struct.unpack("<f", struct.pack("<f", float(value)))[0]


@dataclass(frozen=True)
class MissionItem:
    """One mission item without its sequence number, as MISSION_ITEM_INT carries it.

    ``x``/``y`` are latitude/longitude * 1e7 in global frames (metres * 1e4 in
    local ones), ``z`` is metres (negative below the surface for ArduSub).
    Floats are rounded to float32 on construction so that an item equals its
    own round trip over the wire. The emulator (`sitl.missions`) stores its
    mission as these too; on both sides an item's seq is its index in its mission.

    >>> item = MissionItem(frame=6, command=16, x=338103000, y=-1183939000, z=-1.7)
    >>> item.z == MissionItem.from_msg(item.to_msg(1, 1, seq=3)).z, item.lat
    (True, 33.8103)
    """

    frame: int
    command: int
    x: int
    y: int
    z: float
    param1: float = 0.0
    param2: float = 0.0
    param3: float = 0.0
    param4: float = 0.0
    autocontinue: int = 1

    def __post_init__(self) -> None:
        for name in ("z", "param1", "param2", "param3", "param4"):
            object.__setattr__(self, name, _f32(getattr(self, name)))
        for name in ("frame", "command", "x", "y", "autocontinue"):
            object.__setattr__(self, name, int(getattr(self, name)))

    @property
    def lat(self) -> float:
        """Latitude in degrees (global frames)."""
        return self.x / 1e7

    @property
    def lon(self) -> float:
        """Longitude in degrees (global frames)."""
        return self.y / 1e7

    @classmethod
    def from_msg(cls, msg) -> MissionItem:
        """The item carried by a MISSION_ITEM_INT or a legacy MISSION_ITEM message.

        Raises
        ------
        ValueError
            For a legacy MISSION_ITEM whose ``x`` or ``y`` is not finite (no integer carries it).
        """
        x, y = msg.x, msg.y
        if msg.get_type() == "MISSION_ITEM":
            if not (math.isfinite(x) and math.isfinite(y)):
                raise ValueError(f"item {msg.seq}: x/y {x!r}, {y!r} are not finite")
            scale = 1e7 if msg.frame in SUPPORTED_MISSION_FRAMES else 1e4  # those are the global frames
            x, y = round(x * scale), round(y * scale)
        return cls(
            frame=msg.frame, command=msg.command, x=x, y=y, z=msg.z,
            param1=msg.param1, param2=msg.param2, param3=msg.param3, param4=msg.param4,
            autocontinue=msg.autocontinue,
        )  # fmt: skip

    def to_msg(self, target_system: int, target_component: int, seq: int, *, current: int = 0,
               mission_type: int = MISSION_TYPE):
        """A MISSION_ITEM_INT message carrying this item at ``seq`` (of the mission, or of ``mission_type``)."""
        return mavlink.MAVLink_mission_item_int_message(
            target_system, target_component, seq, self.frame, self.command, current,
            self.autocontinue, self.param1, self.param2, self.param3, self.param4,
            self.x, self.y, self.z, mission_type,
        )  # fmt: skip

    def matches(self, other: MissionItem) -> bool:
        """Equal, comparing frames by meaning (ArduPilot reports frame 3 for 6 on download).

        >>> a = MissionItem(frame=6, command=16, x=1, y=2, z=-2.0)
        >>> a.matches(MissionItem(frame=3, command=16, x=1, y=2, z=-2.0)), a == a
        (True, True)
        """
        if not same_frame(self.frame, other.frame):
            return False
        return self == MissionItem(**{**vars(other), "frame": self.frame})


def waypoint_items(
    waypoints: Iterable[Sequence[float]], home: Sequence[float], depth_m: float
) -> list[MissionItem]:
    """A mission for ArduSub: a home placeholder at seq 0, then one waypoint per point.

    Parameters
    ----------
    waypoints
        ``(lat, lon)`` pairs in degrees, or ``(lat, lon, depth_m)`` triples.
    home
        ``(lat, lon)`` of the placeholder. ArduPilot overwrites item 0 with its
        home position, so without a placeholder the first waypoint would be lost.
    depth_m
        Depth below the surface for points that do not carry their own.

    Returns
    -------
    list of MissionItem
        MAV_CMD_NAV_WAYPOINT items in MAV_FRAME_GLOBAL_RELATIVE_ALT_INT with
        ``z = -depth`` (ArduSub: home is at the surface), seq 0 in MAV_FRAME_GLOBAL at z 0.

    Examples
    --------
    >>> items = waypoint_items([(33.8, -118.4), (33.9, -118.3, 3.0)], home=(33.7, -118.5), depth_m=2.0)
    >>> [(i.frame, i.command, i.x, i.y, i.z) for i in items]
    [(0, 16, 337000000, -1185000000, 0.0), (6, 16, 338000000, -1184000000, -2.0), (6, 16, 339000000, -1183000000, -3.0)]
    """
    placeholder = MissionItem(
        frame=mavlink.MAV_FRAME_GLOBAL,
        command=mavlink.MAV_CMD_NAV_WAYPOINT,
        x=round(home[0] * 1e7),
        y=round(home[1] * 1e7),
        z=0.0,
    )
    items = [placeholder]
    for point in waypoints:
        depth = point[2] if len(point) > 2 else depth_m
        items.append(
            MissionItem(
                frame=mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                command=mavlink.MAV_CMD_NAV_WAYPOINT,
                x=round(point[0] * 1e7),
                y=round(point[1] * 1e7),
                z=-float(depth),
            )
        )
    return items
