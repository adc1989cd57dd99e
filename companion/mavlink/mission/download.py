"""Mission download, ground side, as a sans-IO state machine (see `companion.mavlink.mission`)."""

from __future__ import annotations

import enum

from companion.mavlink import mavlink
from companion.mavlink.mission.items import MissionItem
from companion.mavlink.mission.protocol import (
    ITEM_TIMEOUT_S,
    MAX_RETRIES,
    MISSION_TYPE,
    Endpoints,
    Transfer,
    result_name,
)

_ITEMS = frozenset({"MISSION_ITEM", "MISSION_ITEM_INT"})
# During a download only these ACKs end the transfer; others (ERROR, INVALID_SEQUENCE)
# may be late answers to an earlier upload on the same link and are ignored.
_DOWNLOAD_FATAL_ACKS = frozenset(
    {
        mavlink.MAV_MISSION_DENIED,
        mavlink.MAV_MISSION_UNSUPPORTED,
        mavlink.MAV_MISSION_OPERATION_CANCELLED,
    }
)


class DownloadState(enum.Enum):
    IDLE = "idle"
    SENT_LIST = "sent_list"
    REQUESTING = "requesting"
    DONE = "done"
    FAILED = "failed"


class MissionDownload(Transfer):
    """Download the mission: MISSION_REQUEST_LIST, MISSION_COUNT, one MISSION_REQUEST_INT per item, MISSION_ACK.

    Items are requested one at a time, in order; duplicates and items not asked
    for are ignored. ``items`` holds the mission once ``ok``.

    Examples
    --------
    >>> dl = MissionDownload(Endpoints(target_system=1))
    >>> [m.get_type() for m in dl.start(now=0.0)], dl.state.name
    (['MISSION_REQUEST_LIST'], 'SENT_LIST')
    """

    IDLE, DONE, FAILED, KIND = DownloadState.IDLE, DownloadState.DONE, DownloadState.FAILED, "download"

    def __init__(self, endpoints: Endpoints, mission_type: int = MISSION_TYPE) -> None:
        super().__init__(endpoints, mission_type)
        self.state = DownloadState.IDLE
        self.items: list[MissionItem] = []
        self.count: int | None = None

    def start(self, now: float) -> list:
        """Send MISSION_REQUEST_LIST."""
        self._begin(DownloadState.SENT_LIST, now, ITEM_TIMEOUT_S)
        return [self._list_msg()]

    def on_message(self, msg, now: float) -> list:
        """Handle a message from the vehicle; non-mission and foreign messages are ignored."""
        if self._ignores(msg):
            return []
        kind = msg.get_type()
        if kind == "MISSION_COUNT":
            return self._on_count(msg.count, now)
        if kind in _ITEMS:
            return self._on_item(msg, now)
        if kind == "MISSION_ACK" and msg.type in _DOWNLOAD_FATAL_ACKS:
            self.state = DownloadState.FAILED
            self.error = result_name(msg.type)
        return []

    def poll(self, now: float) -> list:
        """Resend the list request or the item request when their timeouts have passed."""
        if self.done or self.state is DownloadState.IDLE:
            return []
        if self._stalled(now) and self.retries > MAX_RETRIES:
            self.state = DownloadState.FAILED
            self.error = "timeout"
            return []
        if now < self._resend_at:
            return []
        self.resends += 1
        if self.state is DownloadState.SENT_LIST:
            self._resend_at = now + ITEM_TIMEOUT_S
            return [self._list_msg()]
        return self._request_next(now)

    def _on_count(self, count: int, now: float) -> list:
        if self.state is not DownloadState.SENT_LIST:
            return []  # a duplicate answer to a resent MISSION_REQUEST_LIST
        self.count = count
        self._progress(now)
        if count == 0:
            return self._finish()
        self.state = DownloadState.REQUESTING
        return self._request_next(now)

    def _on_item(self, msg, now: float) -> list:
        if self.state is not DownloadState.REQUESTING or msg.seq != len(self.items):
            return []
        try:
            item = MissionItem.from_msg(msg)
        except ValueError as exc:  # a legacy item with NaN coordinates: the vehicle holds nothing usable
            self.state = DownloadState.FAILED
            self.error = str(exc)
            return []
        self.items.append(item)
        self._progress(now)
        if len(self.items) == self.count:
            return self._finish()
        return self._request_next(now)

    def _request_next(self, now: float) -> list:
        self._resend_at = now + ITEM_TIMEOUT_S
        ep = self.endpoints
        return [
            mavlink.MAVLink_mission_request_int_message(
                ep.target_system, ep.target_component, len(self.items), self.mission_type
            )
        ]

    def _finish(self) -> list:
        self.state = DownloadState.DONE
        ep = self.endpoints
        return [
            mavlink.MAVLink_mission_ack_message(
                ep.target_system, ep.target_component, mavlink.MAV_MISSION_ACCEPTED, self.mission_type
            )
        ]

    def _list_msg(self):
        ep = self.endpoints
        return mavlink.MAVLink_mission_request_list_message(
            ep.target_system, ep.target_component, self.mission_type
        )
