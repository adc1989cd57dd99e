"""A vehicle's geofence as MAVLink carries it (``MAV_MISSION_TYPE_FENCE`` items) <-> `companion.areas.Area`.

MAVLink's fence items, each in MAV_FRAME_GLOBAL with ``x``/``y`` = lat/lon * 1e7:

* ``MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION`` (5001) and ``_EXCLUSION``
  (5002): one item per vertex, ``param1`` = the polygon's vertex count, the
  vertices of one polygon consecutive (at least 3, edges not crossing);
* ``MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION`` (5003) and ``_EXCLUSION`` (5004):
  ``param1`` = radius in metres;
* ``MAV_CMD_NAV_FENCE_RETURN_POINT`` (5000): where to go on a breach; no area.

`fence_areas` reads a downloaded fence and refuses one that breaks these rules
(`FenceError` naming the item); `fence_items` builds the items of areas, for
the emulator's preloaded fences and for tools and tests that upload one.

Examples
--------
>>> tri = Area.polygon([(0.0, 0.0), (0.0, 0.001), (0.001, 0.0)], inclusion=False)
>>> items = fence_items([tri, Area.circle((0.0005, 0.0005), 5.0, inclusion=True)])
>>> [(i.command, i.param1) for i in items]
[(5002, 3.0), (5002, 3.0), (5002, 3.0), (5003, 5.0)]
>>> [a.describe() for a in fence_areas(items)]
['exclusion polygon of 3 vertices', 'inclusion circle of 5 m']
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

from companion.areas import Area, AreaError, check_latlon
from companion.mavlink import mavlink
from companion.mavlink.mission import MissionItem

FENCE_TYPE = mavlink.MAV_MISSION_TYPE_FENCE
POLYGON_VERTEX = {
    mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION: True,
    mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION: False,
}
"""Polygon vertex command -> inclusion."""
CIRCLE = {
    mavlink.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION: True,
    mavlink.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION: False,
}
"""Circle command -> inclusion."""
RETURN_POINT = mavlink.MAV_CMD_NAV_FENCE_RETURN_POINT


class FenceError(ValueError):
    """A fence whose items do not describe areas; the message names the item and what is wrong."""


def fence_areas(items: Sequence[MissionItem]) -> list[Area]:
    """The areas of a downloaded fence, in item order (the return point has none).

    Raises
    ------
    FenceError
        A polygon with fewer than 3 vertices or vertex counts that disagree,
        a coordinate that is not on the globe, a radius that is not positive,
        a command that is not a fence item.
    """
    areas, seq = [], 0
    while seq < len(items):
        item = items[seq]
        try:
            if item.command in POLYGON_VERTEX:
                area, used = _polygon(items, seq)
            elif item.command in CIRCLE:
                area, used = Area.circle((item.lat, item.lon), item.param1, CIRCLE[item.command]), 1
            elif item.command == RETURN_POINT:
                area, used = None, 1
                check_latlon(item.lat, item.lon)
            else:
                raise AreaError(f"command {item.command} is not a fence item")
        except AreaError as exc:
            raise FenceError(f"fence item {seq}: {exc}") from None
        if area is not None:
            areas.append(area)
        seq += used
    return areas


def _polygon(items: Sequence[MissionItem], first: int) -> tuple[Area, int]:
    head = items[first]
    count = head.param1
    if not math.isfinite(count) or count != int(count) or count < 3:
        raise AreaError(f"polygon vertex count (param1) is {count!r}; at least 3 are needed")
    count = int(count)
    vertices = items[first:first + count]
    if len(vertices) < count:
        raise AreaError(f"polygon of {count} vertices has only {len(vertices)} items left in the fence")
    for k, v in enumerate(vertices):
        if v.command != head.command or v.param1 != head.param1:
            raise AreaError(f"vertex {k} of a {count}-vertex polygon is item {first + k} with command "
                            f"{v.command} and vertex count {v.param1:g}: the counts disagree")
    return Area.polygon([(v.lat, v.lon) for v in vertices], POLYGON_VERTEX[head.command]), count


def fence_items(areas: Iterable[Area]) -> list[MissionItem]:
    """The fence items of ``areas`` (polygons without holes, circles), as a ground station uploads them.

    Raises
    ------
    FenceError
        For a polygon with holes: a MAVLink fence cannot carry one.
    """
    out = []
    for area in areas:
        if area.is_circle:
            command = next(c for c, inc in CIRCLE.items() if inc == area.inclusion)
            out.append(_item(command, area.centre, area.radius_m))
            continue
        if area.holes:
            raise FenceError(f"{area.describe()} has holes, which a MAVLink fence cannot carry")
        command = next(c for c, inc in POLYGON_VERTEX.items() if inc == area.inclusion)
        out.extend(_item(command, v, len(area.vertices)) for v in area.vertices)
    return out


def _item(command: int, latlon: tuple[float, float], param1: float) -> MissionItem:
    return MissionItem(frame=mavlink.MAV_FRAME_GLOBAL, command=command, x=round(latlon[0] * 1e7),
                       y=round(latlon[1] * 1e7), z=0.0, param1=param1, autocontinue=0)
