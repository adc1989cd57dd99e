"""What upload and download share: the protocol's timeouts, who talks to whom, retry bookkeeping.

Timeouts and retries
--------------------
The MAVLink mission protocol recommends a default timeout of 1500 ms, a
mission-item timeout of 250 ms and at most 5 retries. Read literally (resend
after 250 ms, give up after 5 unanswered resends) an upload over a link losing
30 % of the packets each way fails often: a request/item round trip then fails
with probability 1 - 0.7 * 0.7 = 0.51, six in a row with 0.51**6 ~ 1.8 %, and a
21-item upload has about ten such stalls. So shoal reads the three numbers as:

* `ITEM_TIMEOUT_S` (0.25 s) is how long the uploader waits for the next
  request (or the final ACK) before it resends the item last requested; the
  downloader likewise re-requests the item it is waiting for;
* `COUNT_TIMEOUT_S` (1.5 s) is the default timeout, the length of one *retry
  period*: the vehicle must make progress within it (answer MISSION_COUNT,
  ask for a new item, send a new item) or a retry is counted;
* `MAX_RETRIES` (5) is how many retry periods may pass in a row without
  progress (a request for a new item, a new item received) before the transfer
  fails with ``"timeout"``; progress resets the count. A transfer therefore
  gives up after (MAX_RETRIES + 1) * COUNT_TIMEOUT_S = 9 s without progress,
  while inside that budget an item is resent up to 36 times;
* the openers are resent inside the retry periods too, because a vehicle that
  never hears one cannot help: MISSION_REQUEST_LIST (idempotent) every
  `ITEM_TIMEOUT_S`, MISSION_COUNT every `COUNT_RESEND_S` (0.5 s). A repeated
  count before the vehicle's first request is harmless (ArduPilot restarts the
  transfer from the same sender, PX4 repeats its first request); resending it
  only every 1.5 s would lose 0.3**6 ~ 0.07 % of uploads at 30 % loss to six
  lost counts in a row, and 0.5 s keeps a late duplicate unlikely on links with
  less than about half a second of latency.
"""

from __future__ import annotations

import enum

from dataclasses import dataclass

from companion.mavlink import COMPANION_COMPONENT, mavlink

COUNT_TIMEOUT_S = 1.5
"""Default timeout: resend MISSION_COUNT / MISSION_REQUEST_LIST; length of one retry period."""
ITEM_TIMEOUT_S = 0.25
"""Mission-item timeout: resend the outstanding item (or item request) after this silence."""
MAX_RETRIES = 5
"""Retry periods in a row without progress before a transfer fails with "timeout"."""
COUNT_RESEND_S = 0.5
"""Resend interval of MISSION_COUNT until the vehicle's first request (see the module docstring)."""

MISSION_TYPE = mavlink.MAV_MISSION_TYPE_MISSION
GCS_SYSTEM = 255
"""Default system id of the companion on the MAVLink network (a ground station's)."""


class MissionUploadError(Exception):
    """A mission upload that ended without the vehicle accepting the mission."""


class MissionDownloadError(Exception):
    """A mission download that ended without the whole mission."""


def result_name(code: int) -> str:
    """The ``MAV_MISSION_RESULT`` name of a MISSION_ACK type.

    >>> result_name(0), result_name(13), result_name(200)
    ('MAV_MISSION_ACCEPTED', 'MAV_MISSION_INVALID_SEQUENCE', 'MAV_MISSION_RESULT_200')
    """
    entry = mavlink.enums["MAV_MISSION_RESULT"].get(code)
    return entry.name if entry is not None else f"MAV_MISSION_RESULT_{code}"


@dataclass(frozen=True)
class Endpoints:
    """Who talks to whom: the vehicle (target) and the companion (own ids)."""

    target_system: int
    target_component: int = mavlink.MAV_COMP_ID_AUTOPILOT1
    own_system: int = GCS_SYSTEM
    own_component: int = COMPANION_COMPONENT

    def accepts(self, msg, mission_type: int = MISSION_TYPE) -> bool:
        """Guard clauses: from the vehicle, to us (or broadcast), about ``mission_type`` (by default the mission)."""
        if msg.get_srcSystem() != self.target_system:
            return False
        if msg.get_srcComponent() != self.target_component:
            return False
        if getattr(msg, "target_system", self.own_system) not in (self.own_system, 0):
            return False
        if getattr(msg, "target_component", self.own_component) not in (self.own_component, 0):
            return False
        return getattr(msg, "mission_type", MISSION_TYPE) == mission_type


class Transfer:
    """Retry bookkeeping shared by upload and download: progress, stall periods, resends.

    ``mission_type`` is what is transferred: the mission (the default), or the
    fence (``MAV_MISSION_TYPE_FENCE``), which the same protocol carries apart.
    """

    def __init__(self, endpoints: Endpoints, mission_type: int = MISSION_TYPE) -> None:
        self.endpoints = endpoints
        self.mission_type = mission_type
        self.retries = 0  # retry periods in a row without progress
        self.resends = 0  # messages sent again, over the whole transfer
        self.error: str | None = None
        self._stall_at = 0.0
        self._resend_at = 0.0

    # the subclass's states that begin and end a transfer (members of its own state Enum)
    IDLE: enum.Enum
    DONE: enum.Enum
    FAILED: enum.Enum
    KIND = "transfer"  # what the transfer is called in errors

    @property
    def done(self) -> bool:
        return self.state in (self.DONE, self.FAILED)

    @property
    def ok(self) -> bool:
        return self.state is self.DONE

    def next_due(self) -> float:
        """When `poll` next has something to do (a resend, a retry period's end), monotonic s."""
        return min(self._resend_at, self._stall_at)

    def _begin(self, state: enum.Enum, now: float, resend_s: float) -> None:
        """Leave IDLE for ``state``: the first message goes out at ``now``, again after ``resend_s``."""
        if self.state is not self.IDLE:
            raise RuntimeError(f"{self.KIND} already started (state {self.state.name})")
        self.state = state
        self._progress(now)
        self._resend_at = now + resend_s

    def _ignores(self, msg) -> bool:
        """Guard clauses: not under way, or not the vehicle's answer about this mission type."""
        return self.done or self.state is self.IDLE or not self.endpoints.accepts(msg, self.mission_type)

    def _progress(self, now: float) -> None:
        self.retries = 0
        self._stall_at = now + COUNT_TIMEOUT_S

    def _stalled(self, now: float) -> bool:
        """Whether a retry period just ran out; counts it. False when none did."""
        if now < self._stall_at:
            return False
        self.retries += 1
        self._stall_at = now + COUNT_TIMEOUT_S
        return True
