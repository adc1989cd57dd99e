"""The mission upload/download state machines, driven by scripted and simulated vehicles (no sockets).

`simulate` runs a machine against `mavfakes.SimVehicle` (the vehicle side of
the protocol as ArduPilot has it) over a lossy channel in simulated time.
"""

from __future__ import annotations

import heapq
import random

import pytest
from mavfakes import GCS, GCS_COMP, HOME, VEHICLE, SimVehicle, wire

from companion.mavlink import mavlink
from companion.mavlink.mission import (
    COUNT_RESEND_S,
    COUNT_TIMEOUT_S,
    ITEM_TIMEOUT_S,
    MAX_RETRIES,
    DownloadState,
    Endpoints,
    MissionDownload,
    MissionItem,
    MissionUpload,
    UploadState,
    waypoint_items,
)

EP = Endpoints(target_system=VEHICLE)


def mission(n: int) -> list[MissionItem]:
    """A home placeholder and ``n`` waypoints 1e-5 degrees apart."""
    pts = [(HOME[0] - 1e-5 * i, HOME[1] + 1e-5 * i) for i in range(1, n + 1)]
    return waypoint_items(pts, home=HOME, depth_m=2.0)


def request(seq, legacy=True, **kw):
    cls = mavlink.MAVLink_mission_request_message if legacy else mavlink.MAVLink_mission_request_int_message
    return wire(cls(GCS, GCS_COMP, seq, 0), **kw)


def ack(result, mission_type=0, **kw):
    return wire(mavlink.MAVLink_mission_ack_message(GCS, GCS_COMP, result, mission_type), **kw)


def seqs(msgs):
    return [(m.get_type(), getattr(m, "seq", None)) for m in msgs]


def simulate(machine, vehicle, *, loss=0.0, seed=0, latency_s=0.004, tick_s=0.01, limit_s=120.0):
    """Run ``machine`` against ``vehicle`` over a channel losing ``loss`` of the packets each way.

    Returns the simulated time at which the machine finished.
    """
    rng = random.Random(seed)
    events: list = []
    order = 0

    def send(msgs, to_vehicle, t):
        nonlocal order
        for m in msgs:
            src = (GCS, GCS_COMP) if to_vehicle else (vehicle.sysid, 1)
            if rng.random() >= loss:
                order += 1
                heapq.heappush(events, (t + latency_s, order, to_vehicle, wire(m, *src)))

    send(machine.start(0.0), True, 0.0)
    now = 0.0
    while not machine.done and now < limit_s:
        now += tick_s
        while events and events[0][0] <= now:
            _, _, to_vehicle, msg = heapq.heappop(events)
            if to_vehicle:
                send(vehicle.on_message(msg, now), False, now)
            else:
                send(machine.on_message(msg, now), True, now)
        send(machine.poll(now), True, now)
        send(vehicle.poll(now), False, now)
    return now


# --------------------------------------------------------------------------
# Value types
# --------------------------------------------------------------------------


def test_waypoint_items_home_placeholder_then_waypoints_below_surface():
    items = waypoint_items([(33.81, -118.39), (33.8101, -118.3901, 3.5)], home=HOME, depth_m=2.0)
    assert [(i.frame, i.command, i.x, i.y, i.z) for i in items] == [
        (mavlink.MAV_FRAME_GLOBAL, 16, 338103000, -1183939000, 0.0),
        (mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 16, 338100000, -1183900000, -2.0),
        (mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 16, 338101000, -1183901000, -3.5),
    ]


def test_item_round_trips_through_mission_item_int_and_legacy_mission_item():
    item = MissionItem(frame=6, command=16, x=338103456, y=-1183939876, z=-1.7, param1=2.5)
    assert MissionItem.from_msg(wire(item.to_msg(GCS, GCS_COMP, seq=4))) == item
    legacy = mavlink.MAVLink_mission_item_message(
        GCS, GCS_COMP, 4, 3, 16, 0, 1, 2.5, 0, 0, 0, 33.8103456, -118.3939876, -1.7, 0
    )
    back = MissionItem.from_msg(wire(legacy))
    # float32 degrees: one ulp is 38 (lat 33.8) and 76 (lon 118.4) units of 1e-7 degree
    assert (back.frame, back.z, back.param1) == (3, item.z, 2.5)
    assert abs(back.x - item.x) <= 38 and abs(back.y - item.y) <= 76
    assert back.matches(MissionItem(**{**vars(item), "x": back.x, "y": back.y}))


# --------------------------------------------------------------------------
# Upload, scripted
# --------------------------------------------------------------------------


def test_upload_happy_path_with_legacy_requests():
    items = mission(2)
    up = MissionUpload(items, EP)
    assert seqs(up.start(0.0)) == [("MISSION_COUNT", None)]
    sent = []
    for seq in range(3):
        out = up.on_message(request(seq, legacy=True), 0.01 * (seq + 1))
        sent += [MissionItem.from_msg(wire(m, GCS, GCS_COMP)) for m in out]
        assert seqs(out) == [("MISSION_ITEM_INT", seq)]
    assert up.on_message(ack(mavlink.MAV_MISSION_ACCEPTED), 0.05) == []
    assert (up.state, up.ok, up.error, up.retries, up.resends) == (UploadState.DONE, True, None, 0, 0)
    assert sent == items


def test_upload_answers_mission_request_int_too():
    up = MissionUpload(mission(1), EP)
    up.start(0.0)
    assert seqs(up.on_message(request(0, legacy=False), 0.01)) == [("MISSION_ITEM_INT", 0)]


def test_upload_resends_an_item_that_is_requested_again():
    up = MissionUpload(mission(2), EP)
    up.start(0.0)
    up.on_message(request(0), 0.01)
    up.on_message(request(1), 0.02)
    assert seqs(up.on_message(request(1), 1.02)) == [("MISSION_ITEM_INT", 1)]
    assert (up.sent[1], up.resends, up.state) == (2, 1, UploadState.SENDING_ITEMS)


def test_upload_answers_out_of_order_requests():
    up = MissionUpload(mission(3), EP)
    up.start(0.0)
    out = [up.on_message(request(s), 0.01 * i) for i, s in enumerate([0, 2, 1, 3], start=1)]
    assert [seqs(o) for o in out] == [[("MISSION_ITEM_INT", s)] for s in (0, 2, 1, 3)]
    up.on_message(ack(0), 0.1)
    assert up.ok


def test_upload_ignores_requests_beyond_the_mission():
    up = MissionUpload(mission(1), EP)
    up.start(0.0)
    assert up.on_message(request(5), 0.01) == []
    assert up.state is UploadState.SENT_COUNT


@pytest.mark.parametrize(
    "result, name",
    [(mavlink.MAV_MISSION_NO_SPACE, "MAV_MISSION_NO_SPACE"), (mavlink.MAV_MISSION_UNSUPPORTED_FRAME, "MAV_MISSION_UNSUPPORTED_FRAME")],
)
def test_upload_fails_with_the_ack_error_name(result, name):
    up = MissionUpload(mission(2), EP)
    up.start(0.0)
    up.on_message(request(0), 0.01)
    up.on_message(ack(result), 0.02)
    assert (up.done, up.ok, up.state, up.error) == (True, False, UploadState.FAILED, name)


def test_upload_guard_clauses_ignore_foreign_messages():
    up = MissionUpload(mission(1), EP)
    up.start(0.0)
    foreign = [
        request(0, src_system=2),
        request(0, src_component=154),
        wire(mavlink.MAVLink_mission_request_message(GCS, 1, 0, 0)),  # for another component
        wire(mavlink.MAVLink_mission_request_message(7, GCS_COMP, 0, 0)),  # for another system
        wire(mavlink.MAVLink_mission_request_message(GCS, GCS_COMP, 0, mavlink.MAV_MISSION_TYPE_FENCE)),
        ack(mavlink.MAV_MISSION_ERROR, mission_type=mavlink.MAV_MISSION_TYPE_RALLY),
    ]
    assert [up.on_message(m, 0.01) for m in foreign] == [[]] * len(foreign)
    assert up.state is UploadState.SENT_COUNT


def test_upload_count_timeouts_resend_count_then_fail():
    up = MissionUpload(mission(2), EP)
    up.start(0.0)
    resent_at = []
    t = 0.0
    while not up.done:
        t = round(t + 0.05, 2)
        if seqs(up.poll(t)) == [("MISSION_COUNT", None)]:
            resent_at.append(t)
    # resent every COUNT_RESEND_S until (MAX_RETRIES + 1) retry periods pass without an answer
    assert resent_at == [round(COUNT_RESEND_S * k, 2) for k in range(1, 18)]
    assert (t, up.error, up.resends, up.retries) == (9.0, "timeout", 17, MAX_RETRIES + 1)
    assert (MAX_RETRIES + 1) * COUNT_TIMEOUT_S == 9.0


def test_upload_resends_item_after_item_timeout_when_the_vehicle_stops_asking():
    up = MissionUpload(mission(2), EP)
    up.start(0.0)
    up.on_message(request(0), 0.1)
    assert up.poll(0.1 + ITEM_TIMEOUT_S - 0.01) == []
    assert seqs(up.poll(0.1 + ITEM_TIMEOUT_S)) == [("MISSION_ITEM_INT", 0)]
    assert up.poll(0.1 + ITEM_TIMEOUT_S + 0.01) == []
    assert (up.resends, up.retries) == (1, 0)


def test_upload_retries_exhaust_without_progress():
    up = MissionUpload(mission(2), EP)
    up.start(0.0)
    up.on_message(request(0), 0.0)
    t, resends = 0.0, 0
    while not up.done:
        t = round(t + 0.01, 2)
        resends += len(up.poll(t))
    # no progress for (MAX_RETRIES + 1) default timeouts; item 0 resent every ITEM_TIMEOUT_S meanwhile
    assert (t, up.error, up.retries) == (9.0, "timeout", MAX_RETRIES + 1)
    assert resends == up.resends == 35


def test_upload_progress_resets_retries():
    up = MissionUpload(mission(3), EP)
    up.start(0.0)
    up.on_message(request(0), 0.0)
    t = 0.0
    for _ in range(4 * 150):  # four retry periods without progress
        t = round(t + 0.01, 2)
        up.poll(t)
    assert up.retries == 4
    up.on_message(request(1), t)
    assert up.retries == 0
    up.on_message(request(1), t + 0.5)  # the same request again is no progress
    assert up.retries == 0 and not up.done
    for _ in range(int(5.9 / 0.01)):
        t = round(t + 0.01, 2)
        up.poll(t)
    assert (up.retries, up.done) == (3, False)


def test_upload_invalid_sequence_ack_sends_the_next_item_once_then_waits():
    up = MissionUpload(mission(3), EP)
    up.start(0.0)
    up.on_message(request(0), 0.0)
    assert seqs(up.poll(ITEM_TIMEOUT_S)) == [("MISSION_ITEM_INT", 0)]  # request(1) was lost
    invalid = ack(mavlink.MAV_MISSION_INVALID_SEQUENCE)
    # not fatal: the vehicle holds item 0 and waits for 1, so 1 goes out unasked ...
    assert seqs(up.on_message(invalid, 0.26)) == [("MISSION_ITEM_INT", 1)]
    assert seqs(up.poll(0.26 + ITEM_TIMEOUT_S)) == [("MISSION_ITEM_INT", 1)]
    # ... but only one step past what it asked for; then wait for it to ask again
    assert up.on_message(invalid, 0.52) == []
    assert up.poll(0.52 + COUNT_TIMEOUT_S - 0.01) == []
    assert seqs(up.on_message(request(2), 1.0)) == [("MISSION_ITEM_INT", 2)]
    assert (up.state, up.error, up.retries) == (UploadState.SENDING_ITEMS, None, 0)


def test_upload_a_request_crossing_an_item_sent_unasked_draws_no_second_copy():
    up = MissionUpload(mission(3), EP)  # items 0 (home) to 3
    up.start(0.0)
    up.on_message(request(0), 0.0)
    up.on_message(request(1), 0.1)
    # request(2) is late, not lost: item 1 is resent, and the vehicle answers that copy INVALID_SEQUENCE
    assert seqs(up.poll(0.1 + ITEM_TIMEOUT_S)) == [("MISSION_ITEM_INT", 1)]
    assert seqs(up.on_message(request(2), 0.4)) == [("MISSION_ITEM_INT", 2)]
    assert seqs(up.on_message(ack(mavlink.MAV_MISSION_INVALID_SEQUENCE), 0.41)) == [("MISSION_ITEM_INT", 3)]
    # the vehicle took item 2, asked for 3 and took the unasked copy: its request crossed it
    assert up.on_message(request(3), 0.45) == []
    assert up.sent == {0: 1, 1: 2, 2: 1, 3: 1}
    assert up.on_message(ack(mavlink.MAV_MISSION_ACCEPTED), 0.5) == [] and up.state is UploadState.DONE
    # a copy sent unasked and lost is resent like any item
    up = MissionUpload(mission(2), EP)
    up.start(0.0)
    up.on_message(request(0), 0.0)
    up.poll(ITEM_TIMEOUT_S)
    assert seqs(up.on_message(ack(mavlink.MAV_MISSION_INVALID_SEQUENCE), 0.26)) == [("MISSION_ITEM_INT", 1)]
    assert up.on_message(request(1), 0.3) == []
    assert seqs(up.poll(0.26 + ITEM_TIMEOUT_S)) == [("MISSION_ITEM_INT", 1)]


def test_upload_ignores_accepted_before_the_last_item():
    up = MissionUpload(mission(2), EP)
    up.start(0.0)
    up.on_message(request(0), 0.01)
    up.on_message(ack(mavlink.MAV_MISSION_ACCEPTED), 0.02)
    assert up.state is UploadState.SENDING_ITEMS


def test_upload_error_after_a_single_last_item_is_a_failure():
    up = MissionUpload(mission(1), EP)
    up.start(0.0)
    up.on_message(request(0), 0.01)
    up.on_message(request(1), 0.02)
    up.on_message(ack(mavlink.MAV_MISSION_ERROR), 0.03)
    assert (up.state, up.error) == (UploadState.FAILED, "MAV_MISSION_ERROR")


def test_upload_lost_final_ack_is_verified_by_download():
    items = mission(2)
    vehicle = SimVehicle()
    up = MissionUpload(items, EP)
    out = up.start(0.0)
    # the vehicle receives everything; its final ACCEPTED is lost
    while out:
        replies = [r for m in out for r in vehicle.on_message(wire(m, GCS, GCS_COMP), 0.01)]
        if replies and replies[0].get_type() == "MISSION_ACK":
            break
        out = [o for r in replies for o in up.on_message(wire(r), 0.01)]
    assert vehicle.uploads_completed == 1 and up.state is UploadState.SENDING_ITEMS
    resent = up.poll(0.01 + ITEM_TIMEOUT_S)
    assert seqs(resent) == [("MISSION_ITEM_INT", 2)]
    (error,) = vehicle.on_message(wire(resent[0], GCS, GCS_COMP), 0.3)
    assert error.type == mavlink.MAV_MISSION_ERROR
    out = up.on_message(wire(error), 0.3)
    assert up.state is UploadState.VERIFYING and seqs(out) == [("MISSION_REQUEST_LIST", None)]
    while not up.done:
        out = [o for m in out for r in vehicle.on_message(wire(m, GCS, GCS_COMP), 0.4) for o in up.on_message(wire(r), 0.4)]
    assert (up.ok, up.verified, up.error) == (True, True, None)


def test_upload_empty_mission():
    up = MissionUpload([], EP)
    assert simulate(up, SimVehicle()) < 0.05
    assert up.ok


# --------------------------------------------------------------------------
# Download, scripted
# --------------------------------------------------------------------------


def item_msg(item, seq, **kw):
    return wire(item.to_msg(GCS, GCS_COMP, seq), **kw)


def count_msg(n, **kw):
    return wire(mavlink.MAVLink_mission_count_message(GCS, GCS_COMP, n, 0), **kw)


def test_download_happy_path():
    items = mission(2)
    dl = MissionDownload(EP)
    assert seqs(dl.start(0.0)) == [("MISSION_REQUEST_LIST", None)]
    assert seqs(dl.on_message(count_msg(3), 0.01)) == [("MISSION_REQUEST_INT", 0)]
    assert seqs(dl.on_message(item_msg(items[0], 0), 0.02)) == [("MISSION_REQUEST_INT", 1)]
    assert dl.on_message(item_msg(items[0], 0), 0.02) == []  # duplicate ignored
    assert seqs(dl.on_message(item_msg(items[1], 1), 0.03)) == [("MISSION_REQUEST_INT", 2)]
    (final,) = dl.on_message(item_msg(items[2], 2), 0.04)
    assert (final.get_type(), final.type) == ("MISSION_ACK", mavlink.MAV_MISSION_ACCEPTED)
    assert (dl.state, dl.items, dl.resends) == (DownloadState.DONE, items, 0)


def test_download_of_empty_mission_acks_at_once():
    dl = MissionDownload(EP)
    dl.start(0.0)
    assert seqs(dl.on_message(count_msg(0), 0.01)) == [("MISSION_ACK", None)]
    assert dl.ok and dl.items == []


def test_download_rerequests_after_item_timeout_and_fails_after_retries():
    dl = MissionDownload(EP)
    dl.start(0.0)
    dl.on_message(count_msg(2), 0.0)
    assert seqs(dl.poll(ITEM_TIMEOUT_S)) == [("MISSION_REQUEST_INT", 0)]
    t = ITEM_TIMEOUT_S
    while not dl.done:
        t = round(t + 0.01, 2)
        dl.poll(t)
    assert (t, dl.state, dl.error) == (9.0, DownloadState.FAILED, "timeout")


def test_download_list_request_is_resent_every_item_timeout():
    dl = MissionDownload(EP)
    dl.start(0.0)
    assert dl.poll(ITEM_TIMEOUT_S - 0.01) == []
    assert seqs(dl.poll(ITEM_TIMEOUT_S)) == [("MISSION_REQUEST_LIST", None)]
    assert dl.poll(ITEM_TIMEOUT_S + 0.01) == []
    assert (dl.resends, dl.retries, dl.state) == (1, 0, DownloadState.SENT_LIST)


def test_download_denied_is_fatal_but_a_stray_error_ack_is_not():
    dl = MissionDownload(EP)
    dl.start(0.0)
    dl.on_message(count_msg(2), 0.01)
    dl.on_message(ack(mavlink.MAV_MISSION_ERROR), 0.02)
    assert dl.state is DownloadState.REQUESTING
    dl.on_message(ack(mavlink.MAV_MISSION_DENIED), 0.03)
    assert (dl.state, dl.error) == (DownloadState.FAILED, "MAV_MISSION_DENIED")


def test_download_after_upload_reports_non_int_frames_that_match_by_meaning():
    items = mission(3)
    vehicle = SimVehicle()
    assert simulate(MissionUpload(items, EP), vehicle) < 1.0
    dl = MissionDownload(EP)
    simulate(dl, vehicle)
    assert [i.frame for i in dl.items] == [0, 3, 3, 3]
    assert dl.items[0] == vehicle.home
    assert all(a.matches(b) for a, b in zip(items[1:], dl.items[1:]))


# --------------------------------------------------------------------------
# Lossy channel
# --------------------------------------------------------------------------

SEEDS = range(150)


@pytest.mark.parametrize("rerequest_s", [ITEM_TIMEOUT_S, 1.0], ids=["protocol-timing-vehicle", "ardupilot-vehicle"])
def test_upload_of_21_items_completes_under_30_percent_loss_both_ways(rerequest_s):
    items = mission(20)
    outcomes, durations = [], []
    for seed in SEEDS:
        vehicle = SimVehicle(rerequest_s=rerequest_s)
        up = MissionUpload(items, EP)
        durations.append(simulate(up, vehicle, loss=0.3, seed=seed))
        outcomes.append((up.ok, vehicle.uploads_completed >= 1, vehicle.mission[1:] == items[1:]))
    assert outcomes == [(True, True, True)] * len(SEEDS)
    assert max(durations) < 40.0


def test_download_of_21_items_completes_under_30_percent_loss_both_ways():
    items = mission(20)
    vehicle = SimVehicle()
    simulate(MissionUpload(items, EP), vehicle)
    results = []
    for seed in SEEDS:
        dl = MissionDownload(EP)
        simulate(dl, vehicle, loss=0.3, seed=seed)
        results.append(dl.ok and all(a.matches(b) for a, b in zip(items[1:], dl.items[1:])))
    assert results == [True] * len(SEEDS)


def test_lossless_upload_needs_no_resends():
    up = MissionUpload(mission(20), EP)
    vehicle = SimVehicle()
    assert simulate(up, vehicle) < 0.5
    assert (up.ok, up.resends, up.verified, vehicle.uploads_completed) == (True, 0, False, 1)
