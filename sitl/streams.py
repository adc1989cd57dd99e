"""Telemetry rates of one vehicle: defaults, SET_MESSAGE_INTERVAL and REQUEST_DATA_STREAM.

Rates live on the vehicle, not on a link, so rates a client asked for carry over
to the next connection (as on ArduPilot). Intervals are in sim seconds, so at
``--speedup X`` a 4 Hz stream arrives 4 X times per wall second, like
ArduPilot's SITL.

Default rates (what a client gets without asking for any): HEARTBEAT,
SYS_STATUS, SYSTEM_TIME and MISSION_CURRENT at 1 Hz; GLOBAL_POSITION_INT,
LOCAL_POSITION_NED and ATTITUDE at 4 Hz; OBSTACLE_DISTANCE at the sonar's
``rate_hz``. (A real ArduSub SITL streams only GLOBAL_POSITION_INT, at about
2.5 Hz, until asked; the emulator is more generous so that a client that never
asks still sees >= 4 Hz positions.)
"""

from __future__ import annotations

from companion.mavlink import mavlink

M = mavlink
DEFAULT_RATES_HZ = {
    M.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    M.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    M.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0,
    M.MAVLINK_MSG_ID_MISSION_CURRENT: 1.0,
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 4.0,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 4.0,
    M.MAVLINK_MSG_ID_ATTITUDE: 4.0,
    M.MAVLINK_MSG_ID_HOME_POSITION: 0.0,  # sent when set and on request
    M.MAVLINK_MSG_ID_OBSTACLE_DISTANCE: 5.0,
}

# ArduPilot's REQUEST_DATA_STREAM groups, restricted to what the emulator sends.
STREAM_GROUPS = {
    M.MAV_DATA_STREAM_EXTENDED_STATUS: (M.MAVLINK_MSG_ID_SYS_STATUS, M.MAVLINK_MSG_ID_MISSION_CURRENT),
    M.MAV_DATA_STREAM_POSITION: (M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, M.MAVLINK_MSG_ID_LOCAL_POSITION_NED),
    M.MAV_DATA_STREAM_EXTRA1: (M.MAVLINK_MSG_ID_ATTITUDE,),
    M.MAV_DATA_STREAM_EXTRA3: (M.MAVLINK_MSG_ID_SYSTEM_TIME,),
}


class StreamRates:
    """Which periodic messages are due, by sim time.

    >>> s = StreamRates({0: 1.0, 33: 4.0})
    >>> s.due(0.0), s.due(0.25), s.due(1.0)
    ([0, 33], [33], [0, 33])
    >>> s.set_interval(33, -1), s.due(2.0)
    (True, [0])
    """

    def __init__(self, defaults_hz: dict[int, float]):
        self.defaults_hz = dict(defaults_hz)
        self.interval_s: dict[int, float | None] = {}
        self.next_s: dict[int, float] = {}
        for msg_id in defaults_hz:
            self.set_interval(msg_id, 0)

    def streamable(self, msg_id: int) -> bool:
        return msg_id in self.defaults_hz

    def set_interval(self, msg_id: int, interval_us: float, now_s: float = 0.0) -> bool:
        """SET_MESSAGE_INTERVAL semantics: -1 off, 0 default, > 0 microseconds. False if not streamable."""
        if msg_id not in self.defaults_hz:
            return False
        if interval_us == 0:
            hz = self.defaults_hz[msg_id]
            self.interval_s[msg_id] = 1.0 / hz if hz > 0 else None
        elif interval_us < 0:
            self.interval_s[msg_id] = None
        else:
            self.interval_s[msg_id] = interval_us / 1e6
        self.next_s[msg_id] = now_s
        return True

    def set_rate_hz(self, msg_id: int, hz: float, now_s: float = 0.0) -> None:
        """REQUEST_DATA_STREAM semantics: a rate in Hz, 0 = off."""
        self.set_interval(msg_id, 1e6 / hz if hz > 0 else -1, now_s)

    def interval_us(self, msg_id: int) -> int:
        """MESSAGE_INTERVAL semantics: -1 off, 0 unknown message, else microseconds."""
        if msg_id not in self.defaults_hz:
            return 0
        interval = self.interval_s[msg_id]
        return -1 if interval is None else round(interval * 1e6)

    def request_data_stream(self, stream_id: int, rate_hz: int, start: bool, now_s: float) -> None:
        """Apply REQUEST_DATA_STREAM to a group (MAV_DATA_STREAM_ALL: every group)."""
        groups = STREAM_GROUPS.values() if stream_id == M.MAV_DATA_STREAM_ALL else [STREAM_GROUPS.get(stream_id, ())]
        for group in groups:
            for msg_id in group:
                self.set_rate_hz(msg_id, rate_hz if start else 0, now_s)

    def due(self, now_s: float) -> list[int]:
        """The messages due at ``now_s``; each is then scheduled one interval later."""
        out = []
        eps = 1e-9
        for msg_id, interval in self.interval_s.items():
            if interval is None or now_s + eps < self.next_s[msg_id]:
                continue
            out.append(msg_id)
            nxt = self.next_s[msg_id] + interval
            self.next_s[msg_id] = nxt if nxt > now_s + eps else now_s + interval
        return out
