"""Mission upload, ground side, as a sans-IO state machine (see `companion.mavlink.mission`).

Behaviour of ArduPilot (and so of ArduSub) the uploader copes with, from its
``MissionItemProtocol``:

* it asks with the legacy MISSION_REQUEST (id 40); both kinds are answered with
  MISSION_ITEM_INT;
* an item that is not the one it waits for is answered with MISSION_ACK
  ``MAV_MISSION_INVALID_SEQUENCE`` and the transfer goes on; so that ACK is not
  fatal: it means the vehicle's request for a later item was lost, and the
  uploader stops resending and waits (one default timeout) for the vehicle to
  re-request, which ArduPilot does every second;
* an item arriving after the upload completed is answered with
  ``MAV_MISSION_ERROR``. When the final ``MAV_MISSION_ACCEPTED`` is lost, the
  uploader's resend of the last item draws exactly that error, so an ERROR that
  follows a resent last item is ambiguous: the uploader then downloads the
  mission (state VERIFYING) and succeeds if the vehicle holds what was sent
  (item 0 excepted: ArduPilot overwrites it with home).
"""

from __future__ import annotations

import enum
import logging
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass

from companion.mavlink import mavlink
from companion.mavlink.mission.download import MissionDownload
from companion.mavlink.mission.items import MissionItem
from companion.mavlink.mission.protocol import (
    COUNT_RESEND_S,
    COUNT_TIMEOUT_S,
    ITEM_TIMEOUT_S,
    MAX_RETRIES,
    MISSION_TYPE,
    Endpoints,
    Transfer,
    result_name,
)

log = logging.getLogger(__name__)

_REQUESTS = frozenset({"MISSION_REQUEST", "MISSION_REQUEST_INT"})
# An ERROR answering a resent last item may only mean "the upload is already complete".
_AMBIGUOUS_ACKS = frozenset({mavlink.MAV_MISSION_ERROR})


@dataclass(frozen=True)
class UploadResult:
    """The outcome of one upload: ``error`` is a MAV_MISSION_RESULT name, ``"timeout"`` or None."""

    ok: bool
    error: str | None
    elapsed_s: float
    retries: int
    verified: bool = False


class UploadState(enum.Enum):
    IDLE = "idle"
    SENT_COUNT = "sent_count"
    SENDING_ITEMS = "sending_items"
    VERIFYING = "verifying"
    DONE = "done"
    FAILED = "failed"


class MissionUpload(Transfer):
    """Upload a mission: MISSION_COUNT, answer each request with MISSION_ITEM_INT, await MISSION_ACK.

    States: IDLE -> SENT_COUNT -> SENDING_ITEMS -> DONE or FAILED, with
    SENDING_ITEMS -> VERIFYING -> DONE or FAILED when the final ACK may have
    been lost (see the module docstring).

    Parameters
    ----------
    items
        The whole mission, seq 0 first (for ArduSub, a home placeholder; see `waypoint_items`).
    endpoints
        Vehicle and companion ids; messages not passing `Endpoints.accepts` are ignored.
    mission_type
        The mission (default) or the fence: the same protocol, kept apart by the vehicle.

    Examples
    --------
    >>> up = MissionUpload([], Endpoints(target_system=1))
    >>> [m.get_type() for m in up.start(now=0.0)], up.state.name
    (['MISSION_COUNT'], 'SENT_COUNT')
    >>> up.poll(now=1.6)[0].count, up.retries
    (0, 1)
    """

    IDLE, DONE, FAILED, KIND = UploadState.IDLE, UploadState.DONE, UploadState.FAILED, "upload"

    def __init__(self, items: Sequence[MissionItem], endpoints: Endpoints, mission_type: int = MISSION_TYPE) -> None:
        super().__init__(endpoints, mission_type)
        self.items = list(items)
        self.state = UploadState.IDLE
        self.verified = False
        self.sent: Counter[int] = Counter()  # times each seq was sent
        self._highest = -1  # highest seq the vehicle has asked for
        self._current: int | None = None  # seq last asked for
        self._unasked: int | None = None  # seq sent unasked, until the vehicle asks for it or a later one
        self._verify: MissionDownload | None = None
        self._pending_error: str | None = None

    def start(self, now: float) -> list:
        """Send MISSION_COUNT."""
        self._begin(UploadState.SENT_COUNT, now, COUNT_RESEND_S)
        return [self._count_msg()]

    def on_message(self, msg, now: float) -> list:
        """Handle a message from the vehicle; non-mission and foreign messages are ignored."""
        if self._ignores(msg):
            return []
        if self.state is UploadState.VERIFYING:
            return self._verify_step(self._verify.on_message(msg, now))
        kind = msg.get_type()
        if kind in _REQUESTS:
            return self._on_request(msg.seq, now)
        if kind == "MISSION_ACK":
            return self._on_ack(msg.type, now)
        return []

    def next_due(self) -> float:
        if self.state is UploadState.VERIFYING:
            return self._verify.next_due()
        return super().next_due()

    def poll(self, now: float) -> list:
        """Resend what is outstanding when its timeout has passed; give up after the retries."""
        if self.done or self.state is UploadState.IDLE:
            return []
        if self.state is UploadState.VERIFYING:
            return self._verify_step(self._verify.poll(now))
        if self._stalled(now) and self.retries > MAX_RETRIES:
            return self._fail("timeout")
        if now < self._resend_at:
            return []
        if self.state is UploadState.SENT_COUNT:
            self.resends += 1
            self._resend_at = now + COUNT_RESEND_S
            log.debug("no request after MISSION_COUNT; resending (retry %d)", self.retries)
            return [self._count_msg()]
        return self._send_item(self._current, now)

    # -- transitions --------------------------------------------------------

    def _on_request(self, seq: int, now: float) -> list:
        if seq >= len(self.items):
            log.warning("vehicle %d asked for item %d of a %d-item mission; ignored",
                        self.endpoints.target_system, seq, len(self.items))  # fmt: skip
            return []
        self.state = UploadState.SENDING_ITEMS
        if seq > self._highest:
            self._highest = seq
            self._progress(now)
        self._current = seq
        crossed, self._unasked = seq == self._unasked, None
        if crossed:
            # the vehicle asked for the item sent unasked while it was on its way: it was only late
            # asking, not deaf. A second copy would reach it after the first, as an item out of
            # sequence, and its INVALID_SEQUENCE would send the next one unasked: every later item
            # twice. A lost copy is resent after ITEM_TIMEOUT_S like any item.
            return []
        return self._send_item(seq, now)

    def _on_ack(self, result: int, now: float) -> list:
        last = len(self.items) - 1
        if result == mavlink.MAV_MISSION_ACCEPTED:
            if last < 0 or self.sent[last] > 0:
                self.state = UploadState.DONE
                return []
            log.debug("ACCEPTED before the last item was sent: stale, ignored")
            return []
        if result == mavlink.MAV_MISSION_INVALID_SEQUENCE:
            return self._on_invalid_sequence(now)
        if result in _AMBIGUOUS_ACKS and last >= 0 and self.sent[last] >= 2:
            return self._start_verify(result_name(result), now)
        return self._fail(result_name(result))

    def _on_invalid_sequence(self, now: float) -> list:
        """ArduPilot's answer to an item it did not ask for: it holds ``_current`` and wants the next.

        Its request for the next item was lost. ArduPilot takes any item whose seq
        is the one it waits for, so send the next item once without being asked;
        if that guess was wrong too, stop resending and wait (one default timeout)
        for the vehicle to ask again.
        """
        if self._current == self._highest and self._current + 1 < len(self.items):
            log.debug("vehicle %d has item %d; sending %d unasked",
                      self.endpoints.target_system, self._current, self._current + 1)  # fmt: skip
            self._current += 1
            self._unasked = self._current
            return self._send_item(self._current, now)
        self._resend_at = now + COUNT_TIMEOUT_S
        return []

    def _send_item(self, seq: int, now: float) -> list:
        if self.sent[seq]:
            self.resends += 1
        self.sent[seq] += 1
        self._resend_at = now + ITEM_TIMEOUT_S
        ep = self.endpoints
        return [self.items[seq].to_msg(ep.target_system, ep.target_component, seq, mission_type=self.mission_type)]

    def _start_verify(self, error: str, now: float) -> list:
        log.info("vehicle %d answered the resent last item with %s; verifying by download",
                 self.endpoints.target_system, error)  # fmt: skip
        self.state = UploadState.VERIFYING
        self._pending_error = error
        self._verify = MissionDownload(self.endpoints, self.mission_type)
        return self._verify.start(now)

    def _verify_step(self, out: list) -> list:
        dl = self._verify
        if not dl.done:
            return out
        self.resends += dl.resends
        if dl.ok and _same_items(self.items, dl.items, skip_home=self.mission_type == MISSION_TYPE):
            self.state = UploadState.DONE
            self.verified = True
            return out
        return out + self._fail(self._pending_error if dl.ok else dl.error)

    def _fail(self, error: str) -> list:
        self.state = UploadState.FAILED
        self.error = error
        log.info("upload to vehicle %d failed: %s", self.endpoints.target_system, error)
        return []

    def _count_msg(self):
        ep = self.endpoints
        return mavlink.MAVLink_mission_count_message(
            ep.target_system, ep.target_component, len(self.items), self.mission_type
        )


def _same_items(sent: Sequence[MissionItem], held: Sequence[MissionItem], skip_home: bool) -> bool:
    """Whether the vehicle holds the items sent; a mission's item 0 is skipped (ArduPilot writes home there)."""
    first = 1 if skip_home else 0
    return len(sent) == len(held) and all(a.matches(b) for a, b in zip(sent[first:], held[first:]))
