"""The vehicle side of the MAVLink mission protocol, as a sans-IO state machine.

`MissionServer` takes decoded MAVLink messages and the time, and returns the
messages to send; it never touches a socket, so every transition is testable
with plain message objects. It behaves like ArduSub:

Upload (one transaction at a time, with one partner link)::

    IDLE --MISSION_COUNT(n>0)--> RECEIVING --item 0..n-1--> IDLE + MISSION_ACK ACCEPTED
                                     |  every REQUEST_RETRY_S without the expected item: request it again
                                     |  another item: MISSION_ACK INVALID_SEQUENCE, still waiting
                                     |  UPLOAD_TIMEOUT_S without a valid item: MISSION_ACK OPERATION_CANCELLED
                                     |  a bad item: MISSION_ACK <error>, back to IDLE
                                     '  MISSION_ACK from the partner (it cancelled): back to IDLE

* Items are staged and swapped in only when the last one arrives, so a failed
  or abandoned upload leaves the previous mission untouched: the vehicle never
  holds half a mission.
* Items are requested with the legacy MISSION_REQUEST (id 40), as ArduSub does,
  or MISSION_REQUEST_INT if ``request_int``; MISSION_ITEM_INT and the legacy
  MISSION_ITEM are both accepted. An item out of order (a duplicate, or one
  from the future) is answered with MISSION_ACK INVALID_SEQUENCE and the upload
  goes on, as in ArduPilot's MissionItemProtocol.
* Item 0 is home: whatever the uploader sent there is replaced by the home
  position (frame 0, like ArduPilot).
* MISSION_COUNT 0 clears the mission (home stays); so does MISSION_CLEAR_ALL.
* A second link that starts an upload while one is running gets
  MAV_MISSION_DENIED; the running partner may restart with a new MISSION_COUNT.

Download: MISSION_REQUEST_LIST -> MISSION_COUNT; then each MISSION_REQUEST_INT
is answered with MISSION_ITEM_INT and each legacy MISSION_REQUEST with
MISSION_ITEM. Frames are reported by their non-INT numbers (3 for 6, 0 for 5,
10 for 11), as ArduPilot does.

The mission is stored as a tuple of `companion.mavlink.mission.MissionItem`, the
value type the companion uploads; an item's sequence number is its index in the
tuple. `MissionItem` rounds its floats to float32 as the wire does, so a
download sends back exactly the values `check_item` stored.

A server keeps the items of one ``mission_type``: this one the mission
(``MAV_MISSION_TYPE_MISSION``), `sitl.fences.FenceServer` the geofence, through
three hooks (`_check`, `_accepted`, `_kept`); messages of another type are
answered MAV_MISSION_UNSUPPORTED, and messages whose
target_system/target_component are not ours (or 0) are ignored.

Timeouts run on the clock the caller passes in; the emulator passes wall-clock
time, because the partner on the other end of the link times out on its own wall
clock whatever the simulation speed-up.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

from companion.grid import GridSpec
from companion.mavlink import mavlink
from companion.mavlink.mission import MissionItem

REQUEST_RETRY_S = 0.5  # ask again for the expected item after this long without it
UPLOAD_TIMEOUT_S = 8.0  # abandon an upload after this long without a valid item (ArduPilot: 8 s)
ACK_REPEAT_S = 5.0  # after an upload, a repeated last item is answered with the ACK again

ACCEPTED_FRAMES = frozenset({0, 3, 5, 6, 10, 11})  # GLOBAL*, GLOBAL_RELATIVE_ALT*, GLOBAL_TERRAIN_ALT*
REPORTED_FRAME = {6: 3, 5: 0, 11: 10}  # what a download reports for an INT frame
NAV_COMMANDS = frozenset({mavlink.MAV_CMD_NAV_WAYPOINT})
DO_COMMANDS = frozenset({mavlink.MAV_CMD_DO_CHANGE_SPEED})
SUPPORTED_COMMANDS = NAV_COMMANDS | DO_COMMANDS
MISSION_TYPE = mavlink.MAV_MISSION_TYPE_MISSION


class UploadState(enum.Enum):
    IDLE = "idle"
    RECEIVING = "receiving"


@dataclass(frozen=True)
class Area:
    """The latitude/longitude box in which waypoints are accepted (degrees).

    >>> a = Area.of_grid(GridSpec(10, 10, 1.0, 0.0, 0.0), margin_m=2.0)
    >>> a.contains(-0.00005, 0.00005), a.contains(0.001, 0.0)
    (True, False)
    """

    lat_min: float
    lat_max: float
    lon_min: float
    lon_max: float

    @classmethod
    def of_grid(cls, grid: GridSpec, margin_m: float) -> Area:
        north_lat, west_lon = grid.ne_to_latlon(margin_m, -margin_m)
        south_lat, east_lon = grid.ne_to_latlon(-grid.rows * grid.cell_m - margin_m, grid.cols * grid.cell_m + margin_m)
        return cls(south_lat, north_lat, west_lon, east_lon)

    def contains(self, lat: float, lon: float) -> bool:
        return self.lat_min <= lat <= self.lat_max and self.lon_min <= lon <= self.lon_max


@dataclass(frozen=True)
class Reply:
    """A message to send: to one link, or to every link when ``link`` is None."""

    link: int | None
    msg: object


@dataclass
class Outcome:
    """What handling one message produced: replies, and whether the active mission changed."""

    replies: list[Reply] = field(default_factory=list)
    mission_changed: bool = False


@dataclass
class _Upload:
    """A running upload: who sends it, how many items, what has arrived."""

    link: int
    sysid: int
    compid: int
    count: int
    started_s: float
    staged: list[MissionItem] = field(default_factory=list)
    last_request_s: float = 0.0
    last_item_s: float = 0.0

    @property
    def expected(self) -> int:
        return len(self.staged)


@dataclass
class _Finished:
    """The last completed upload, so that a repeated last item gets its ACK again."""

    link: int
    last_seq: int
    at_s: float


class MissionServer:
    """The mission store of one vehicle and the protocol that fills and reads it.

    Parameters
    ----------
    sysid, compid : this vehicle's MAVLink ids (messages for others are ignored).
    home : the home item (item 0); `set_home` moves it. None: no home (the fence has none).
    area : where waypoints may lie; items outside get INVALID_PARAM5_X / PARAM6_Y.
    request_int : ask for items with MISSION_REQUEST_INT instead of MISSION_REQUEST.
    max_items : the largest count accepted (MAV_MISSION_NO_SPACE above it).
    upload_timeout_s : give an upload up after this long without a valid item.

    Examples
    --------
    >>> home = MissionItem(frame=0, command=16, x=0, y=0, z=0.0)
    >>> srv = MissionServer(1, 1, home, Area(-1, 1, -1, 1))
    >>> count = mavlink.MAVLink_mission_count_message(1, 1, 2, 0)
    >>> [r.msg.get_type() for r in srv.handle(7, count, now_s=0.0).replies], srv.state
    (['MISSION_REQUEST'], <UploadState.RECEIVING: 'receiving'>)
    """

    def __init__(self, sysid: int, compid: int, home: MissionItem | None, area: Area,
                 request_int: bool = False, max_items: int = 700, upload_timeout_s: float = UPLOAD_TIMEOUT_S):
        self.sysid = sysid
        self.compid = compid
        self.area = area
        self.request_int = request_int
        self.max_items = max_items
        self.upload_timeout_s = upload_timeout_s
        self.items: tuple[MissionItem, ...] = (home,) if home is not None else ()  # item i is seq i
        self.current_seq = 0  # reported as ``current`` on download; kept by the vehicle
        self._upload: _Upload | None = None
        self._finished: _Finished | None = None

    @property
    def state(self) -> UploadState:
        return UploadState.IDLE if self._upload is None else UploadState.RECEIVING

    @property
    def home(self) -> MissionItem:
        return self.items[0]

    def set_home(self, lat: float, lon: float, alt_m: float) -> None:
        """Move home (item 0) to a position."""
        home = MissionItem(frame=mavlink.MAV_FRAME_GLOBAL, command=mavlink.MAV_CMD_NAV_WAYPOINT,
                           x=round(lat * 1e7), y=round(lon * 1e7), z=alt_m)
        self.items = (home,) + self.items[1:]

    # ------------------------------------------------------------------
    # Input
    # ------------------------------------------------------------------

    def handle(self, link: int, msg, now_s: float) -> Outcome:
        """Process one message from ``link``; messages that are not ours give an empty outcome."""
        kind = msg.get_type()
        handler = self._HANDLERS.get(kind)
        if handler is None or not self._for_us(msg):
            return Outcome()
        if getattr(msg, "mission_type", MISSION_TYPE) != self.mission_type:
            return Outcome() if kind == "MISSION_ACK" else self._unsupported_type(link, msg)
        return handler(self, link, msg, now_s)

    def poll(self, now_s: float) -> list[Reply]:
        """Timeouts: ask again for the expected item, or give the upload up."""
        up = self._upload
        if up is None:
            return []
        if now_s - max(up.last_item_s, up.started_s) >= self.upload_timeout_s:
            self._upload = None
            return [self._ack(up.link, up.sysid, up.compid, mavlink.MAV_MISSION_OPERATION_CANCELLED)]
        if now_s - up.last_request_s >= REQUEST_RETRY_S:
            return [self._request(up, now_s)]
        return []

    def _for_us(self, msg) -> bool:
        return msg.target_system in (0, self.sysid) and msg.target_component in (0, self.compid)

    def _unsupported_type(self, link: int, msg) -> Outcome:
        ack = mavlink.MAVLink_mission_ack_message(msg.get_srcSystem(), msg.get_srcComponent(),
                                                  mavlink.MAV_MISSION_UNSUPPORTED, msg.mission_type)
        return Outcome([Reply(link, ack)])

    # ------------------------------------------------------------------
    # Upload
    # ------------------------------------------------------------------

    def _on_count(self, link: int, msg, now_s: float) -> Outcome:
        src, comp = msg.get_srcSystem(), msg.get_srcComponent()
        if self._upload is not None and self._upload.link != link:
            return Outcome([self._ack(link, src, comp, mavlink.MAV_MISSION_DENIED)])
        self._upload = None
        if msg.count > self.max_items:
            return Outcome([self._ack(link, src, comp, mavlink.MAV_MISSION_NO_SPACE)])
        if msg.count == 0:
            self.items = self._kept()
            self._finished = None
            return Outcome([self._ack(link, src, comp, mavlink.MAV_MISSION_ACCEPTED)], mission_changed=True)
        self._upload = _Upload(link, src, comp, msg.count, started_s=now_s)
        return Outcome([self._request(self._upload, now_s)])

    def _on_item(self, link: int, msg, now_s: float) -> Outcome:
        up = self._upload
        if up is None or up.link != link:
            return Outcome(self._repeat_final_ack(link, msg, now_s))
        if msg.seq >= up.count:
            self._upload = None
            return Outcome([self._ack(link, up.sysid, up.compid, mavlink.MAV_MISSION_INVALID_SEQUENCE)])
        if msg.seq != up.expected:
            # a duplicate or an item from the future: ArduPilot answers INVALID_SEQUENCE and goes on
            # waiting for the one it asked for (asking again every REQUEST_RETRY_S). Asking again at
            # once drew one more copy of every later item from an uploader that had resent one: on a
            # loaded companion, uploads of twice the messages
            return Outcome([self._ack(link, up.sysid, up.compid, mavlink.MAV_MISSION_INVALID_SEQUENCE)])
        error, item = self._check(msg)
        if error != mavlink.MAV_MISSION_ACCEPTED:
            self._upload = None
            return Outcome([self._ack(link, up.sysid, up.compid, error)])
        up.staged.append(item)
        up.last_item_s = now_s
        if up.expected < up.count:
            return Outcome([self._request(up, now_s)])
        return self._complete(up, now_s)

    def _complete(self, up: _Upload, now_s: float) -> Outcome:
        self._upload = None
        accepted = self._accepted(tuple(up.staged))
        if isinstance(accepted, int):
            return Outcome([self._ack(up.link, up.sysid, up.compid, accepted)])
        self.items = accepted
        self._finished = _Finished(up.link, up.count - 1, now_s)
        return Outcome([self._ack(up.link, up.sysid, up.compid, mavlink.MAV_MISSION_ACCEPTED)], mission_changed=True)

    def _repeat_final_ack(self, link: int, msg, now_s: float) -> list[Reply]:
        """The partner did not hear our final ACK and sent its last item again: ACK again."""
        done = self._finished
        if done is None or done.link != link or msg.seq != done.last_seq or now_s - done.at_s > ACK_REPEAT_S:
            return []
        return [self._ack(link, msg.get_srcSystem(), msg.get_srcComponent(), mavlink.MAV_MISSION_ACCEPTED)]

    def _on_ack(self, link: int, msg, now_s: float) -> Outcome:
        if self._upload is not None and self._upload.link == link:
            self._upload = None  # the partner cancelled
        return Outcome()

    def _request(self, up: _Upload, now_s: float) -> Reply:
        up.last_request_s = now_s
        if self.request_int:
            msg = mavlink.MAVLink_mission_request_int_message(up.sysid, up.compid, up.expected, self.mission_type)
        else:
            msg = mavlink.MAVLink_mission_request_message(up.sysid, up.compid, up.expected, self.mission_type)
        return Reply(up.link, msg)

    def _ack(self, link: int, sysid: int, compid: int, result: int) -> Reply:
        return Reply(link, mavlink.MAVLink_mission_ack_message(sysid, compid, result, self.mission_type))

    # ------------------------------------------------------------------
    # Download, clear
    # ------------------------------------------------------------------

    def _on_request_list(self, link: int, msg, now_s: float) -> Outcome:
        count = mavlink.MAVLink_mission_count_message(msg.get_srcSystem(), msg.get_srcComponent(),
                                                      len(self.items), self.mission_type)
        return Outcome([Reply(link, count)])

    def _on_request_item(self, link: int, msg, now_s: float) -> Outcome:
        src, comp = msg.get_srcSystem(), msg.get_srcComponent()
        if not 0 <= msg.seq < len(self.items):
            return Outcome([self._ack(link, src, comp, mavlink.MAV_MISSION_INVALID_SEQUENCE)])
        item = self.items[msg.seq]
        current = int(msg.seq == self.current_seq)
        if msg.get_type() == "MISSION_REQUEST_INT":
            return Outcome([Reply(link, item.to_msg(src, comp, msg.seq, current=current,
                                                    mission_type=self.mission_type))])
        return Outcome([Reply(link, legacy_item_msg(item, src, comp, msg.seq, current=current,
                                                    mission_type=self.mission_type))])

    def _on_clear_all(self, link: int, msg, now_s: float) -> Outcome:
        if self._upload is not None and self._upload.link == link:
            self._upload = None
        self.items = self._kept()
        self._finished = None
        ack = self._ack(link, msg.get_srcSystem(), msg.get_srcComponent(), mavlink.MAV_MISSION_ACCEPTED)
        return Outcome([ack], mission_changed=True)

    # ------------------------------------------------------------------
    # What this server keeps (the mission; `sitl.fences.FenceServer`: the fence)
    # ------------------------------------------------------------------

    mission_type = MISSION_TYPE

    def _check(self, msg) -> tuple[int, MissionItem | None]:
        """One uploaded item: (MAV_MISSION_RESULT, the item to stage)."""
        return check_item(msg, self.area)

    def _accepted(self, staged: tuple[MissionItem, ...]) -> tuple[MissionItem, ...] | int:
        """The items to keep after a complete upload, or the MAV_MISSION_RESULT refusing them: home stays item 0."""
        return (self.items[0],) + staged[1:]

    def _kept(self) -> tuple[MissionItem, ...]:
        """What a clear leaves: home."""
        return self.items[:1]

    _HANDLERS = {
        "MISSION_COUNT": _on_count,
        "MISSION_ITEM_INT": _on_item,
        "MISSION_ITEM": _on_item,
        "MISSION_ACK": _on_ack,
        "MISSION_REQUEST_LIST": _on_request_list,
        "MISSION_REQUEST_INT": _on_request_item,
        "MISSION_REQUEST": _on_request_item,
        "MISSION_CLEAR_ALL": _on_clear_all,
    }


def check_item(msg, area: Area) -> tuple[int, MissionItem | None]:
    """Validate a MISSION_ITEM_INT or MISSION_ITEM; return (MAV_MISSION_RESULT, item to store or None).

    Frames 0, 3, 5, 6, 10, 11 are accepted (and MAV_FRAME_MISSION for DO_
    commands); commands other than NAV_WAYPOINT and DO_CHANGE_SPEED are
    MAV_MISSION_UNSUPPORTED; a waypoint off the area or NaN is
    INVALID_PARAM5_X (latitude) or INVALID_PARAM6_Y (longitude). Item 0 (home)
    is not position-checked: it is overwritten. The item is stored with the
    frame a download reports (`REPORTED_FRAME`); its seq is its index in the mission.

    >>> a = Area(33.0, 34.0, -119.0, -118.0)
    >>> ok = mavlink.MAVLink_mission_item_int_message(1, 1, 1, 6, 16, 0, 1, 0, 0, 0, 0, 338100000, -1183900000, -2.0)
    >>> check_item(ok, a)[0] == mavlink.MAV_MISSION_ACCEPTED, check_item(ok, a)[1].frame
    (True, 3)
    >>> ned = mavlink.MAVLink_mission_item_int_message(1, 1, 1, 1, 16, 0, 1, 0, 0, 0, 0, 0, 0, -2.0)
    >>> check_item(ned, a)[0] == mavlink.MAV_MISSION_UNSUPPORTED_FRAME
    True
    """
    is_do = msg.command in DO_COMMANDS
    if msg.frame not in ACCEPTED_FRAMES and not (is_do and msg.frame == mavlink.MAV_FRAME_MISSION):
        return mavlink.MAV_MISSION_UNSUPPORTED_FRAME, None
    if msg.command not in SUPPORTED_COMMANDS:
        return mavlink.MAV_MISSION_UNSUPPORTED, None
    scale = 1e7 if msg.get_type() == "MISSION_ITEM_INT" else 1.0
    lat, lon = msg.x / scale, msg.y / scale
    if msg.command in NAV_COMMANDS and msg.seq > 0:
        error = _position_error(lat, lon, msg.z, area)
        if error != mavlink.MAV_MISSION_ACCEPTED:
            return error, None
    finite = math.isfinite(lat) and math.isfinite(lon)
    item = MissionItem(
        frame=REPORTED_FRAME.get(msg.frame, msg.frame), command=msg.command,
        x=round(lat * 1e7) if finite else 0, y=round(lon * 1e7) if finite else 0,
        z=msg.z if math.isfinite(msg.z) else 0.0,
        param1=msg.param1, param2=msg.param2, param3=msg.param3, param4=msg.param4,
        autocontinue=msg.autocontinue,
    )
    return mavlink.MAV_MISSION_ACCEPTED, item


def legacy_item_msg(item: MissionItem, target_system: int, target_component: int, seq: int, *, current: int = 0,
                    mission_type: int = MISSION_TYPE):
    """A legacy MISSION_ITEM carrying ``item`` at ``seq``, with ``x``/``y`` in float degrees.

    The counterpart of `MissionItem.to_msg` for a partner that asked with
    MISSION_REQUEST. Like `check_item` reading a MISSION_ITEM, it scales ``x``/``y``
    by 1e7 whatever the frame: the emulator holds only global positions and DO_
    items. In float32, degrees keep a position to within about a metre.

    >>> item = MissionItem(frame=3, command=16, x=332500000, y=-1187500000, z=-2.0)
    >>> msg = legacy_item_msg(item, 255, 190, seq=1, current=1)
    >>> msg.get_type(), msg.seq, msg.current, msg.x, msg.y
    ('MISSION_ITEM', 1, 1, 33.25, -118.75)
    """
    return mavlink.MAVLink_mission_item_message(
        target_system, target_component, seq, item.frame, item.command, current,
        item.autocontinue, item.param1, item.param2, item.param3, item.param4,
        item.lat, item.lon, item.z, mission_type,
    )  # fmt: skip


def _position_error(lat: float, lon: float, z: float, area: Area) -> int:
    if not math.isfinite(lat) or not area.lat_min <= lat <= area.lat_max:
        return mavlink.MAV_MISSION_INVALID_PARAM5_X
    if not math.isfinite(lon) or not area.lon_min <= lon <= area.lon_max:
        return mavlink.MAV_MISSION_INVALID_PARAM6_Y
    if not math.isfinite(z):
        return mavlink.MAV_MISSION_INVALID_PARAM7
    return mavlink.MAV_MISSION_ACCEPTED
