"""Geofences over the mission protocol: the companion's transfer machines against the emulator's fence store,
message by message without sockets, and the rules a downloaded fence must keep (`companion.fence`)."""

from __future__ import annotations

import math

import pytest

from companion.areas import Area
from companion.fence import FENCE_TYPE, FenceError, fence_areas, fence_items
from companion.mavlink import mavlink
from companion.mavlink.mission import Endpoints, MissionDownload, MissionItem, MissionUpload
from sitl.fences import FenceServer
from sitl.missions import Area as WaypointArea
from sitl.missions import MissionServer

M = mavlink
LINK = 1
ENDPOINTS = Endpoints(target_system=1, target_component=1)
EXC_POLY, INC_POLY = M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION, M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION
EXC_CIRCLE, INC_CIRCLE = M.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION, M.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION
SQUARE = [(33.81, -118.39), (33.81, -118.38), (33.80, -118.38), (33.80, -118.39)]
FENCE = fence_items([Area.polygon(SQUARE, inclusion=False), Area.circle((33.805, -118.385), 12.5, inclusion=True)])


def stamp(msg, sysid: int, compid: int):
    """Give a message a sender, as the parser would."""
    msg.pack(M.MAVLink(None, srcSystem=sysid, srcComponent=compid))
    return msg


def run(machine, server, now: float = 0.0, sent: list | None = None):
    """Shuttle messages between a ground-side machine and a vehicle-side server until the machine is done."""
    out = machine.start(now)
    for _ in range(100):
        if sent is not None:
            sent.extend(out)
        replies = [r.msg for m in out for r in server.handle(LINK, stamp(m, 255, 191), now).replies]
        out = [o for r in replies for o in machine.on_message(stamp(r, 1, 1), now)]
        if machine.done:
            return machine
    raise AssertionError("transfer did not end")


def item(command: int, lat: float, lon: float, param1: float) -> MissionItem:
    return MissionItem(frame=0, command=command, x=round(lat * 1e7), y=round(lon * 1e7), z=0.0, param1=param1)


def test_a_fence_uploads_with_legacy_requests_and_downloads_back_unchanged():
    srv = FenceServer(1, 1)
    sent = []
    up = run(MissionUpload(FENCE, ENDPOINTS, FENCE_TYPE), srv, sent=sent)
    assert up.ok and srv.items == tuple(FENCE)
    assert {m.get_type() for m in sent} == {"MISSION_COUNT", "MISSION_ITEM_INT"}
    assert all(m.mission_type == FENCE_TYPE for m in sent)
    dl = run(MissionDownload(ENDPOINTS, FENCE_TYPE), srv)
    assert dl.ok and dl.items == list(FENCE) and {i.frame for i in dl.items} == {0}
    assert [a.describe() for a in fence_areas(dl.items)] == ["exclusion polygon of 4 vertices",
                                                             "inclusion circle of 12.5 m"]


def test_the_vehicle_asks_for_fence_items_with_legacy_mission_request_like_ardusub():
    srv = FenceServer(1, 1)
    count = stamp(M.MAVLink_mission_count_message(1, 1, 2, FENCE_TYPE), 255, 191)
    (reply,) = srv.handle(LINK, count, 0.0).replies
    assert (reply.msg.get_type(), reply.msg.seq, reply.msg.mission_type) == ("MISSION_REQUEST", 0, FENCE_TYPE)


def test_mission_and_fence_stores_are_apart():
    home = MissionItem(frame=0, command=16, x=338000000, y=-1184000000, z=0.0)
    mission = MissionServer(1, 1, home, WaypointArea(33.0, 34.0, -119.0, -118.0))
    fence = FenceServer(1, 1, items=tuple(FENCE))
    # a mission server refuses fence transfers, a fence server mission ones: the vehicle routes by mission_type
    assert not run(MissionUpload(FENCE, ENDPOINTS, FENCE_TYPE), mission).ok
    assert run(MissionUpload(FENCE, ENDPOINTS, FENCE_TYPE), mission).error == "MAV_MISSION_UNSUPPORTED"
    assert run(MissionUpload([home], ENDPOINTS), fence).error == "MAV_MISSION_UNSUPPORTED"
    assert mission.items == (home,) and fence.items == tuple(FENCE)


def test_a_fence_that_does_not_describe_areas_is_refused_whole_and_the_old_one_kept():
    srv = FenceServer(1, 1, items=tuple(FENCE))
    bad = [item(EXC_POLY, *SQUARE[k], 4) for k in range(3)] + [item(EXC_CIRCLE, 33.8, -118.4, 5.0)]
    up = run(MissionUpload(bad, ENDPOINTS, FENCE_TYPE), srv)
    assert (up.ok, up.error, srv.items) == (False, "MAV_MISSION_ERROR", tuple(FENCE))


def test_count_zero_and_clear_all_empty_the_fence():
    srv = FenceServer(1, 1, items=tuple(FENCE))
    assert run(MissionUpload([], ENDPOINTS, FENCE_TYPE), srv).ok and srv.items == ()
    srv.items = tuple(FENCE)
    clear = stamp(M.MAVLink_mission_clear_all_message(1, 1, FENCE_TYPE), 255, 191)
    (ack,) = srv.handle(LINK, clear, 0.0).replies
    assert (ack.msg.type, ack.msg.mission_type, srv.items) == (M.MAV_MISSION_ACCEPTED, FENCE_TYPE, ())


def poly(command: int, counts: list[float]) -> list[MissionItem]:
    return [item(command, *SQUARE[k % 4], n) for k, n in enumerate(counts)]


BAD_FENCES = [
    (poly(EXC_POLY, [2, 2]), "fence item 0: polygon vertex count (param1) is 2.0; at least 3 are needed"),
    (poly(EXC_POLY, [4, 4, 3, 4]), "fence item 0: vertex 2 of a 4-vertex polygon is item 2 with command 5002 and "
                                   "vertex count 3: the counts disagree"),
    (poly(INC_POLY, [4, 4, 4]) , "fence item 0: polygon of 4 vertices has only 3 items left in the fence"),
    (poly(EXC_POLY, [3, 3]) + poly(INC_POLY, [3]), "fence item 0: vertex 2 of a 3-vertex polygon is item 2 with "
                                                   "command 5001"),
    (poly(EXC_POLY, [3, 3, 3])[:2] + [item(EXC_POLY, 95.0, -118.39, 3)],
     "fence item 0: latitude 95.0 is not in [-90, 90]"),
    ([item(EXC_CIRCLE, 33.8, 200.0, 5.0)], "fence item 0: longitude 200.0 is not in [-180, 180]"),
    ([item(EXC_CIRCLE, 33.8, -118.4, 5.0), item(INC_CIRCLE, 33.8, -118.4, -3.0)],
     "fence item 1: circle radius -3.0 m is not a positive number"),
    ([item(EXC_CIRCLE, 33.8, -118.4, math.nan)], "fence item 0: circle radius nan m is not a positive number"),
    ([item(M.MAV_CMD_NAV_WAYPOINT, 33.8, -118.4, 0.0)], "fence item 0: command 16 is not a fence item"),
]


@pytest.mark.parametrize("items, message", BAD_FENCES)
def test_bad_fence_items_are_refused_naming_the_item(items, message):
    with pytest.raises(FenceError) as exc:
        fence_areas(items)
    assert str(exc.value).startswith(message), str(exc.value)


def test_a_legacy_fence_item_with_nan_coordinates_ends_the_download_with_a_message():
    dl = MissionDownload(ENDPOINTS, FENCE_TYPE)
    dl.start(0.0)
    dl.on_message(stamp(M.MAVLink_mission_count_message(255, 191, 1, FENCE_TYPE), 1, 1), 0.0)
    nan_item = M.MAVLink_mission_item_message(255, 191, 0, 0, EXC_CIRCLE, 0, 0, 5.0, 0, 0, 0, math.nan, -118.4, 0.0,
                                              FENCE_TYPE)
    dl.on_message(stamp(nan_item, 1, 1), 0.0)
    assert (dl.ok, dl.error) == (False, "item 0: x/y nan, -118.4 are not finite")


def test_mission_transfers_ignore_fence_messages():
    up = MissionUpload([MissionItem(frame=0, command=16, x=0, y=0, z=0.0)], ENDPOINTS)
    up.start(0.0)
    fence_request = stamp(M.MAVLink_mission_request_message(255, 191, 0, FENCE_TYPE), 1, 1)
    assert up.on_message(fence_request, 0.0) == [] and up.sent[0] == 0
