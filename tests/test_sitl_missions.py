"""The vehicle-side mission protocol state machine (sitl.missions), driven without sockets."""

from __future__ import annotations

import math

import pytest

from companion.mavlink import mavlink
from companion.mavlink.mission import MissionItem
from sitl.missions import (
    REQUEST_RETRY_S,
    UPLOAD_TIMEOUT_S,
    Area,
    MissionServer,
    UploadState,
)

M = mavlink
GCS, GCS_COMP, LINK, OTHER_LINK = 255, 190, 1, 2
AREA = Area(lat_min=33.0, lat_max=34.0, lon_min=-119.0, lon_max=-118.0)
HOME = MissionItem(frame=M.MAV_FRAME_GLOBAL, command=M.MAV_CMD_NAV_WAYPOINT, x=335000000, y=-1185000000, z=0.0)


def stamp(msg, sysid: int = GCS, compid: int = GCS_COMP):
    """Give a message a sender, as the parser would."""
    msg.pack(M.MAVLink(None, srcSystem=sysid, srcComponent=compid))
    return msg


def count(n: int, mission_type: int = 0, target: int = 1):
    return stamp(M.MAVLink_mission_count_message(target, 1, n, mission_type))


def item_int(seq: int, lat: float = 33.5, lon: float = -118.5, frame: int = 6, command: int = 16, z: float = -2.0):
    return stamp(M.MAVLink_mission_item_int_message(
        1, 1, seq, frame, command, 0, 1, 0, 0, 0, 0, round(lat * 1e7), round(lon * 1e7), z, 0))


def item_legacy(seq: int, lat: float, lon: float, frame: int = 3):
    return stamp(M.MAVLink_mission_item_message(1, 1, seq, frame, 16, 0, 1, 0, 0, 0, 0, lat, lon, -2.0, 0))


def kinds(outcome_or_replies) -> list[tuple]:
    """(type, seq-or-result, link) of each reply, for exact comparisons."""
    replies = getattr(outcome_or_replies, "replies", outcome_or_replies)
    out = []
    for r in replies:
        m = r.msg
        key = m.type if m.get_type() == "MISSION_ACK" else getattr(m, "seq", getattr(m, "count", None))
        out.append((m.get_type(), key, r.link))
    return out


def upload(srv: MissionServer, items, now: float = 0.0, link: int = LINK):
    """Run an upload to completion; return the replies to the last item."""
    srv.handle(link, count(len(items)), now)
    out = None
    for msg in items:
        out = srv.handle(link, msg, now)
    return out


@pytest.fixture
def srv() -> MissionServer:
    return MissionServer(1, 1, HOME, AREA)


def test_upload_requests_each_item_with_legacy_requests_and_swaps_in_at_the_end(srv):
    assert kinds(srv.handle(LINK, count(3), 0.0)) == [("MISSION_REQUEST", 0, LINK)]
    assert kinds(srv.handle(LINK, item_int(0, 0.0, 0.0), 0.1)) == [("MISSION_REQUEST", 1, LINK)]
    assert kinds(srv.handle(LINK, item_int(1), 0.2)) == [("MISSION_REQUEST", 2, LINK)]
    assert len(srv.items) == 1  # nothing swapped in yet
    done = srv.handle(LINK, item_legacy(2, 33.6, -118.6), 0.3)
    assert kinds(done) == [("MISSION_ACK", M.MAV_MISSION_ACCEPTED, LINK)] and done.mission_changed
    assert srv.state is UploadState.IDLE
    assert [(seq, i.frame, i.x, i.y) for seq, i in enumerate(srv.items)] == [
        (0, 0, 335000000, -1185000000),  # home, not what was uploaded at seq 0
        (1, 3, 335000000, -1185000000),  # frame 6 stored (and reported) as 3
        (2, 3, 336000000, -1186000000),
    ]
    ack = done.replies[0].msg
    assert (ack.target_system, ack.target_component, ack.mission_type) == (GCS, GCS_COMP, 0)


def test_request_int_option_asks_with_mission_request_int():
    srv = MissionServer(1, 1, HOME, AREA, request_int=True)
    assert kinds(srv.handle(LINK, count(2), 0.0)) == [("MISSION_REQUEST_INT", 0, LINK)]


def test_an_out_of_order_or_repeated_item_is_answered_with_invalid_sequence_and_the_upload_goes_on(srv):
    srv.handle(LINK, count(3), 0.0)
    srv.handle(LINK, item_int(0), 0.0)
    assert kinds(srv.handle(LINK, item_int(2), 0.1)) == [("MISSION_ACK", M.MAV_MISSION_INVALID_SEQUENCE, LINK)]
    assert kinds(srv.handle(LINK, item_int(0), 0.2)) == [("MISSION_ACK", M.MAV_MISSION_INVALID_SEQUENCE, LINK)]
    assert srv.state is UploadState.RECEIVING
    assert kinds(srv.handle(LINK, item_int(1), 0.3)) == [("MISSION_REQUEST", 2, LINK)]


@pytest.mark.parametrize(
    ("bad", "result"),
    [
        (item_int(1, frame=M.MAV_FRAME_LOCAL_NED), M.MAV_MISSION_UNSUPPORTED_FRAME),
        (item_int(1, frame=M.MAV_FRAME_LOCAL_ENU), M.MAV_MISSION_UNSUPPORTED_FRAME),
        (item_int(1, frame=M.MAV_FRAME_BODY_FRD), M.MAV_MISSION_UNSUPPORTED_FRAME),
        (item_int(1, command=M.MAV_CMD_NAV_LAND), M.MAV_MISSION_UNSUPPORTED),
        (item_int(1, lat=35.0), M.MAV_MISSION_INVALID_PARAM5_X),
        (item_int(1, lon=-117.0), M.MAV_MISSION_INVALID_PARAM6_Y),
        (item_legacy(1, math.nan, -118.5), M.MAV_MISSION_INVALID_PARAM5_X),
        (item_legacy(1, 33.5, math.nan), M.MAV_MISSION_INVALID_PARAM6_Y),
        (item_int(1, z=math.nan), M.MAV_MISSION_INVALID_PARAM7),
        (item_int(7), M.MAV_MISSION_INVALID_SEQUENCE),  # beyond the count
    ],
)
def test_a_bad_item_ends_the_upload_with_its_error_and_keeps_the_old_mission(srv, bad, result):
    upload(srv, [item_int(0), item_int(1, 33.1, -118.1)])
    old = srv.items
    srv.handle(LINK, count(2), 1.0)
    srv.handle(LINK, item_int(0), 1.0)
    out = srv.handle(LINK, bad, 1.1)
    assert kinds(out) == [("MISSION_ACK", result, LINK)] and not out.mission_changed
    assert srv.items == old and srv.state is UploadState.IDLE


@pytest.mark.parametrize("frame", [0, 3, 5, 6, 10, 11])
def test_global_frames_are_accepted_and_reported_by_their_non_int_number(srv, frame):
    upload(srv, [item_int(0), item_int(1, frame=frame)])
    assert srv.items[1].frame == {5: 0, 6: 3, 11: 10}.get(frame, frame)


def test_do_change_speed_is_accepted_in_the_mission_frame(srv):
    speed = stamp(M.MAVLink_mission_item_int_message(1, 1, 1, M.MAV_FRAME_MISSION, M.MAV_CMD_DO_CHANGE_SPEED,
                                                     0, 1, 1, 0.5, -1, 0, 0, 0, 0, 0))
    upload(srv, [item_int(0), speed])
    assert (srv.items[1].command, srv.items[1].param2) == (M.MAV_CMD_DO_CHANGE_SPEED, 0.5)


def test_too_many_items_is_no_space_and_count_zero_clears():
    srv = MissionServer(1, 1, HOME, AREA, max_items=3)
    assert kinds(srv.handle(LINK, count(4), 0.0)) == [("MISSION_ACK", M.MAV_MISSION_NO_SPACE, LINK)]
    upload(srv, [item_int(0), item_int(1)])
    cleared = srv.handle(LINK, count(0), 1.0)
    assert kinds(cleared) == [("MISSION_ACK", M.MAV_MISSION_ACCEPTED, LINK)] and cleared.mission_changed
    assert srv.items == (HOME,)


def test_a_silent_partner_is_asked_again_then_given_up_with_operation_cancelled(srv):
    upload(srv, [item_int(0), item_int(1, 33.1, -118.1)])
    old = srv.items
    srv.handle(LINK, count(3), 10.0)
    srv.handle(LINK, item_int(0), 10.0)
    assert srv.poll(10.0 + REQUEST_RETRY_S / 2) == []
    assert kinds(srv.poll(10.0 + REQUEST_RETRY_S)) == [("MISSION_REQUEST", 1, LINK)]
    assert kinds(srv.poll(10.0 + UPLOAD_TIMEOUT_S)) == [("MISSION_ACK", M.MAV_MISSION_OPERATION_CANCELLED, LINK)]
    assert srv.state is UploadState.IDLE and srv.items == old
    assert srv.poll(30.0) == []


def test_a_second_link_is_denied_while_an_upload_runs_and_the_partner_may_restart(srv):
    srv.handle(LINK, count(3), 0.0)
    assert kinds(srv.handle(OTHER_LINK, count(2), 0.1)) == [("MISSION_ACK", M.MAV_MISSION_DENIED, OTHER_LINK)]
    assert kinds(srv.handle(LINK, count(2), 0.2)) == [("MISSION_REQUEST", 0, LINK)]
    assert srv.handle(OTHER_LINK, item_int(0), 0.3).replies == []  # not our partner: ignored


def test_the_partner_cancelling_with_mission_ack_ends_the_upload(srv):
    srv.handle(LINK, count(3), 0.0)
    srv.handle(LINK, stamp(M.MAVLink_mission_ack_message(1, 1, M.MAV_MISSION_OPERATION_CANCELLED, 0)), 0.1)
    assert srv.state is UploadState.IDLE and srv.poll(100.0) == []


def test_other_mission_types_are_unsupported_and_other_targets_ignored(srv):
    fence = count(2, mission_type=M.MAV_MISSION_TYPE_FENCE)
    assert kinds(srv.handle(LINK, fence, 0.0)) == [("MISSION_ACK", M.MAV_MISSION_UNSUPPORTED, LINK)]
    assert srv.handle(LINK, fence, 0.0).replies[0].msg.mission_type == M.MAV_MISSION_TYPE_FENCE
    assert srv.handle(LINK, count(2, target=9), 0.0).replies == []
    assert srv.state is UploadState.IDLE


def test_download_reports_count_then_items_in_the_kind_that_was_asked_for(srv):
    upload(srv, [item_int(0), item_int(1, 33.25, -118.75)])
    listing = srv.handle(LINK, stamp(M.MAVLink_mission_request_list_message(1, 1, 0)), 1.0)
    assert kinds(listing) == [("MISSION_COUNT", 2, LINK)]
    by_int = srv.handle(LINK, stamp(M.MAVLink_mission_request_int_message(1, 1, 1, 0)), 1.0).replies[0].msg
    assert (by_int.get_type(), by_int.frame, by_int.x, by_int.y, by_int.z) == ("MISSION_ITEM_INT", 3, 332500000, -1187500000, -2.0)
    legacy = srv.handle(LINK, stamp(M.MAVLink_mission_request_message(1, 1, 1, 0)), 1.0).replies[0].msg
    assert (legacy.get_type(), legacy.x, legacy.y) == ("MISSION_ITEM", 33.25, -118.75)
    beyond = srv.handle(LINK, stamp(M.MAVLink_mission_request_int_message(1, 1, 2, 0)), 1.0)
    assert kinds(beyond) == [("MISSION_ACK", M.MAV_MISSION_INVALID_SEQUENCE, LINK)]


def test_a_repeated_last_item_after_completion_gets_the_ack_again(srv):
    upload(srv, [item_int(0), item_int(1)], now=0.0)
    assert kinds(srv.handle(LINK, item_int(1), 1.0)) == [("MISSION_ACK", M.MAV_MISSION_ACCEPTED, LINK)]
    assert srv.handle(OTHER_LINK, item_int(1), 1.0).replies == []


def test_clear_all_keeps_home_and_cancels_a_running_upload(srv):
    upload(srv, [item_int(0), item_int(1)])
    srv.handle(LINK, count(3), 1.0)
    out = srv.handle(LINK, stamp(M.MAVLink_mission_clear_all_message(1, 1, 0)), 1.1)
    assert kinds(out) == [("MISSION_ACK", M.MAV_MISSION_ACCEPTED, LINK)] and out.mission_changed
    assert srv.items == (HOME,) and srv.state is UploadState.IDLE


def test_set_home_rewrites_item_0_of_the_active_mission(srv):
    upload(srv, [item_int(0), item_int(1)])
    srv.set_home(33.25, -118.25, 0.0)
    assert (srv.items[0].x, srv.items[0].y, len(srv.items)) == (332500000, -1182500000, 2)
