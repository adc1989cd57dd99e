"""The MAVLink mission protocol, ground (companion) side, as sans-IO state machines.

`MissionUpload` and `MissionDownload` never touch a socket. They are driven by
three calls, each returning the MAVLink messages to send:

* ``start(now)``: begin the transfer;
* ``on_message(msg, now)``: a message arrived from the vehicle;
* ``poll(now)``: time passed (resends, retries and give-up are driven by it).

``done``, ``ok`` and ``error`` (a ``MAV_MISSION_RESULT`` name or ``"timeout"``)
tell the outcome. `companion.mavlink.link.VehicleLink` feeds them from its reader
thread; the tests feed them from a scripted vehicle.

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
import struct
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

from companion.mavlink import COMPANION_COMPONENT, mavlink, same_frame

log = logging.getLogger(__name__)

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

_REQUESTS = frozenset({"MISSION_REQUEST", "MISSION_REQUEST_INT"})
_ITEMS = frozenset({"MISSION_ITEM", "MISSION_ITEM_INT"})
# An ERROR answering a resent last item may only mean "the upload is already complete".
_AMBIGUOUS_ACKS = frozenset({mavlink.MAV_MISSION_ERROR})
# During a download only these ACKs end the transfer; others (ERROR, INVALID_SEQUENCE)
# may be late answers to an earlier upload on the same link and are ignored.
_DOWNLOAD_FATAL_ACKS = frozenset(
    {
        mavlink.MAV_MISSION_DENIED,
        mavlink.MAV_MISSION_UNSUPPORTED,
        mavlink.MAV_MISSION_OPERATION_CANCELLED,
    }
)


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


def _f32(value: float) -> float:
    """``value`` rounded to float32, as it travels in a MAVLink float field."""
    return struct.unpack("<f", struct.pack("<f", float(value)))[0]


def _is_global(frame: int) -> bool:
    return frame in (
        mavlink.MAV_FRAME_GLOBAL,
        mavlink.MAV_FRAME_GLOBAL_INT,
        mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
        mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
        mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT,
        mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT,
    )


# --------------------------------------------------------------------------
# Value types
# --------------------------------------------------------------------------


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
        """The item carried by a MISSION_ITEM_INT or a legacy MISSION_ITEM message."""
        x, y = msg.x, msg.y
        if msg.get_type() == "MISSION_ITEM":
            scale = 1e7 if _is_global(msg.frame) else 1e4
            x, y = round(x * scale), round(y * scale)
        return cls(
            frame=msg.frame, command=msg.command, x=x, y=y, z=msg.z,
            param1=msg.param1, param2=msg.param2, param3=msg.param3, param4=msg.param4,
            autocontinue=msg.autocontinue,
        )  # fmt: skip

    def to_msg(self, target_system: int, target_component: int, seq: int, *, current: int = 0):
        """A MISSION_ITEM_INT message carrying this item at ``seq``."""
        return mavlink.MAVLink_mission_item_int_message(
            target_system, target_component, seq, self.frame, self.command, current,
            self.autocontinue, self.param1, self.param2, self.param3, self.param4,
            self.x, self.y, self.z, MISSION_TYPE,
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


@dataclass(frozen=True)
class UploadResult:
    """The outcome of one upload: ``error`` is a MAV_MISSION_RESULT name, ``"timeout"`` or None."""

    ok: bool
    error: str | None
    elapsed_s: float
    retries: int
    verified: bool = False


# --------------------------------------------------------------------------
# Shared plumbing
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class Endpoints:
    """Who talks to whom: the vehicle (target) and the companion (own ids)."""

    target_system: int
    target_component: int = mavlink.MAV_COMP_ID_AUTOPILOT1
    own_system: int = GCS_SYSTEM
    own_component: int = COMPANION_COMPONENT

    def accepts(self, msg) -> bool:
        """Guard clauses: from the vehicle, to us (or broadcast), about the mission (not fence/rally)."""
        if msg.get_srcSystem() != self.target_system:
            return False
        if msg.get_srcComponent() != self.target_component:
            return False
        if getattr(msg, "target_system", self.own_system) not in (self.own_system, 0):
            return False
        if getattr(msg, "target_component", self.own_component) not in (self.own_component, 0):
            return False
        return getattr(msg, "mission_type", MISSION_TYPE) == MISSION_TYPE


class _Transfer:
    """Retry bookkeeping shared by upload and download: progress, stall periods, resends."""

    def __init__(self, endpoints: Endpoints) -> None:
        self.endpoints = endpoints
        self.retries = 0  # retry periods in a row without progress
        self.resends = 0  # messages sent again, over the whole transfer
        self.error: str | None = None
        self._stall_at = 0.0
        self._resend_at = 0.0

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


# --------------------------------------------------------------------------
# Upload
# --------------------------------------------------------------------------


class UploadState(enum.Enum):
    IDLE = "idle"
    SENT_COUNT = "sent_count"
    SENDING_ITEMS = "sending_items"
    VERIFYING = "verifying"
    DONE = "done"
    FAILED = "failed"


class MissionUpload(_Transfer):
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

    Examples
    --------
    >>> up = MissionUpload([], Endpoints(target_system=1))
    >>> [m.get_type() for m in up.start(now=0.0)], up.state.name
    (['MISSION_COUNT'], 'SENT_COUNT')
    >>> up.poll(now=1.6)[0].count, up.retries
    (0, 1)
    """

    def __init__(self, items: Sequence[MissionItem], endpoints: Endpoints) -> None:
        super().__init__(endpoints)
        self.items = list(items)
        self.state = UploadState.IDLE
        self.verified = False
        self.sent: Counter[int] = Counter()  # times each seq was sent
        self._highest = -1  # highest seq the vehicle has asked for
        self._current: int | None = None  # seq last asked for
        self._verify: MissionDownload | None = None
        self._pending_error: str | None = None

    @property
    def done(self) -> bool:
        return self.state in (UploadState.DONE, UploadState.FAILED)

    @property
    def ok(self) -> bool:
        return self.state is UploadState.DONE

    def start(self, now: float) -> list:
        """Send MISSION_COUNT."""
        if self.state is not UploadState.IDLE:
            raise RuntimeError(f"upload already started (state {self.state.name})")
        self.state = UploadState.SENT_COUNT
        self._progress(now)
        self._resend_at = now + COUNT_RESEND_S
        return [self._count_msg()]

    def on_message(self, msg, now: float) -> list:
        """Handle a message from the vehicle; non-mission and foreign messages are ignored."""
        if self.done or self.state is UploadState.IDLE or not self.endpoints.accepts(msg):
            return []
        if self.state is UploadState.VERIFYING:
            return self._verify_step(self._verify.on_message(msg, now))
        kind = msg.get_type()
        if kind in _REQUESTS:
            return self._on_request(msg.seq, now)
        if kind == "MISSION_ACK":
            return self._on_ack(msg.type, now)
        return []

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
            return self._send_item(self._current, now)
        self._resend_at = now + COUNT_TIMEOUT_S
        return []

    def _send_item(self, seq: int, now: float) -> list:
        if self.sent[seq]:
            self.resends += 1
        self.sent[seq] += 1
        self._resend_at = now + ITEM_TIMEOUT_S
        ep = self.endpoints
        return [self.items[seq].to_msg(ep.target_system, ep.target_component, seq)]

    def _start_verify(self, error: str, now: float) -> list:
        log.info("vehicle %d answered the resent last item with %s; verifying by download",
                 self.endpoints.target_system, error)  # fmt: skip
        self.state = UploadState.VERIFYING
        self._pending_error = error
        self._verify = MissionDownload(self.endpoints)
        return self._verify.start(now)

    def _verify_step(self, out: list) -> list:
        dl = self._verify
        if not dl.done:
            return out
        self.resends += dl.resends
        if dl.ok and _same_mission(self.items, dl.items):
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
            ep.target_system, ep.target_component, len(self.items), MISSION_TYPE
        )


def _same_mission(sent: Sequence[MissionItem], held: Sequence[MissionItem]) -> bool:
    """Whether the vehicle holds the mission sent; item 0 is skipped (ArduPilot writes home there)."""
    return len(sent) == len(held) and all(a.matches(b) for a, b in zip(sent[1:], held[1:]))


# --------------------------------------------------------------------------
# Download
# --------------------------------------------------------------------------


class DownloadState(enum.Enum):
    IDLE = "idle"
    SENT_LIST = "sent_list"
    REQUESTING = "requesting"
    DONE = "done"
    FAILED = "failed"


class MissionDownload(_Transfer):
    """Download the mission: MISSION_REQUEST_LIST, MISSION_COUNT, one MISSION_REQUEST_INT per item, MISSION_ACK.

    Items are requested one at a time, in order; duplicates and items not asked
    for are ignored. ``items`` holds the mission once ``ok``.

    Examples
    --------
    >>> dl = MissionDownload(Endpoints(target_system=1))
    >>> [m.get_type() for m in dl.start(now=0.0)], dl.state.name
    (['MISSION_REQUEST_LIST'], 'SENT_LIST')
    """

    def __init__(self, endpoints: Endpoints) -> None:
        super().__init__(endpoints)
        self.state = DownloadState.IDLE
        self.items: list[MissionItem] = []
        self.count: int | None = None

    @property
    def done(self) -> bool:
        return self.state in (DownloadState.DONE, DownloadState.FAILED)

    @property
    def ok(self) -> bool:
        return self.state is DownloadState.DONE

    def start(self, now: float) -> list:
        """Send MISSION_REQUEST_LIST."""
        if self.state is not DownloadState.IDLE:
            raise RuntimeError(f"download already started (state {self.state.name})")
        self.state = DownloadState.SENT_LIST
        self._progress(now)
        self._resend_at = now + ITEM_TIMEOUT_S
        return [self._list_msg()]

    def on_message(self, msg, now: float) -> list:
        """Handle a message from the vehicle; non-mission and foreign messages are ignored."""
        if self.done or self.state is DownloadState.IDLE or not self.endpoints.accepts(msg):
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
        self.items.append(MissionItem.from_msg(msg))
        self._progress(now)
        if len(self.items) == self.count:
            return self._finish()
        return self._request_next(now)

    def _request_next(self, now: float) -> list:
        self._resend_at = now + ITEM_TIMEOUT_S
        ep = self.endpoints
        return [
            mavlink.MAVLink_mission_request_int_message(
                ep.target_system, ep.target_component, len(self.items), MISSION_TYPE
            )
        ]

    def _finish(self) -> list:
        self.state = DownloadState.DONE
        ep = self.endpoints
        return [
            mavlink.MAVLink_mission_ack_message(
                ep.target_system, ep.target_component, mavlink.MAV_MISSION_ACCEPTED, MISSION_TYPE
            )
        ]

    def _list_msg(self):
        ep = self.endpoints
        return mavlink.MAVLink_mission_request_list_message(
            ep.target_system, ep.target_component, MISSION_TYPE
        )
