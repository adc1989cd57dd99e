"""The link's picture of its vehicle: telemetry messages in, `VehicleState` snapshots out.

The reader thread hands each message to a handler here; a handler refuses
(and counts as ``bad_values``) positions off the globe and NaN attitudes or
local positions, so the state keeps the last good values. Every change
replaces the snapshot and wakes the threads waiting for one.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import replace

from companion.mavlink import mavlink
from companion.mavlink.connection import RECV_POLL_S, LinkCounters
from companion.mavlink.fleet_clock import FleetClock
from companion.mavlink.vehicle_state import (
    GlobalPosition,
    Heartbeat,
    Home,
    LocalPosition,
    ObstacleReading,
    VehicleState,
)

log = logging.getLogger(__name__)

OBSTACLE_QUEUE_SIZE = 256
"""Readings kept for a slow consumer; older ones are dropped (and counted)."""
_NOT_AUTOPILOTS = frozenset(
    {mavlink.MAV_TYPE_GCS, mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_TYPE_GIMBAL, mavlink.MAV_TYPE_CAMERA}
)


def is_autopilot(heartbeat) -> bool:
    """Whether a HEARTBEAT is an autopilot's, not a ground station's, a companion's or a camera's."""
    return heartbeat.type not in _NOT_AUTOPILOTS and heartbeat.autopilot != mavlink.MAV_AUTOPILOT_INVALID


def _on_globe(lat_e7: int, lon_e7: int) -> bool:
    """Whether a latitude/longitude in 1e-7 degrees can exist.

    >>> _on_globe(338103000, -1183939000), _on_globe(910000000, 0)
    (True, False)
    """
    return -900_000_000 <= lat_e7 <= 900_000_000 and -1_800_000_000 <= lon_e7 <= 1_800_000_000


class Telemetry:
    """The latest `VehicleState` of one vehicle, its fleet clock and its sonar readings.

    Parameters
    ----------
    sysid, name
        The vehicle's system id and how logs name it.
    counters
        Where refused values and dropped sonar readings are counted.
    closing
        Set when the link closes; waiting stops then.
    home_arrived
        Called when a HOME_POSITION has been taken, so that it is no longer asked for.
    """

    def __init__(
        self, sysid: int, name: str, counters: LinkCounters, closing: threading.Event,
        home_arrived: Callable[[], None], on_position: Callable[[GlobalPosition, float | None], None] | None = None,
    ) -> None:  # fmt: skip
        self.name = name
        self._on_position = on_position  # (the position, the fleet clock then), on the reader thread
        self.counters = counters
        self.clock = FleetClock()
        self.obstacles: queue.Queue[ObstacleReading] = queue.Queue(maxsize=OBSTACLE_QUEUE_SIZE)
        self._closing = closing
        self._home_arrived = home_arrived
        self._state = VehicleState(sysid=sysid)
        self._changed = threading.Condition()

    @property
    def state(self) -> VehicleState:
        """The latest snapshot (replaced, never mutated, by the reader thread)."""
        return self._state

    def update(self, **changes) -> None:
        # the reader thread and a command's caller (`set_current`) both update: one at a time
        with self._changed:
            self._state = replace(self._state, **changes)
            self._changed.notify_all()

    def wait_until(self, predicate, timeout_s: float) -> bool:
        """Block until ``predicate(state)`` holds or ``timeout_s`` passes (or the link closes); return it."""
        deadline = time.monotonic() + timeout_s
        with self._changed:
            while not predicate(self._state):
                remaining = deadline - time.monotonic()
                if remaining <= 0 or self._closing.is_set():
                    return predicate(self._state)
                # positions go stale without any message: wake up at least every RECV_POLL_S
                self._changed.wait(min(remaining, RECV_POLL_S * 4))
        return True

    def wake_waiters(self) -> None:
        """Wake every thread in `wait_until`, so that it sees the link closing."""
        with self._changed:
            self._changed.notify_all()

    # -- message handlers (reader thread) ------------------------------------

    def handlers(self):
        """The handler of each telemetry message kind: ``handler(msg, now)``."""
        return {
            "HEARTBEAT": self._on_heartbeat,
            "GLOBAL_POSITION_INT": self._on_global_position,
            "LOCAL_POSITION_NED": self._on_local_position,
            "ATTITUDE": self._on_attitude,
            "HOME_POSITION": self._on_home,
            "SYSTEM_TIME": self._on_system_time,
            "MISSION_CURRENT": lambda m, now: self.update(mission_current=m.seq, mission_total=m.total),
            "MISSION_ITEM_REACHED": lambda m, now: self.update(last_reached=m.seq),
            "OBSTACLE_DISTANCE": self._on_obstacle,
            "STATUSTEXT": lambda m, now: log.info("%s: STATUSTEXT %s", self.name, m.text),
        }

    def _on_heartbeat(self, msg, now: float) -> None:
        if not is_autopilot(msg):
            return  # another companion or GCS using the vehicle's system id
        hb = Heartbeat(
            time_s=now, armed=bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED), base_mode=msg.base_mode,
            custom_mode=msg.custom_mode, system_status=msg.system_status, mav_type=msg.type,
        )  # fmt: skip
        self.update(heartbeat=hb)

    def _refuse(self, msg, why: str) -> None:
        """Count (and log at debug level) a message whose values cannot be true; the state keeps the last good one."""
        self.counters.bad_values += 1
        log.debug("%s: %s refused: %s", self.name, msg.get_type(), why)

    def _on_global_position(self, msg, now: float) -> None:
        if msg.lat == 0 and msg.lon == 0:
            return  # no fix yet
        if not _on_globe(msg.lat, msg.lon):
            self._refuse(msg, f"lat/lon {msg.lat}/{msg.lon} (1e-7 deg) off the globe")
            return
        pos = GlobalPosition.from_msg(msg, now)
        heading = self._state.heading_deg if self._state.heading_deg is not None else pos.heading_deg
        self.update(position=pos, heading_deg=heading)
        if self._on_position is not None:
            self._on_position(pos, self.clock.now(now))

    def _on_local_position(self, msg, now: float) -> None:
        if not all(math.isfinite(v) for v in (msg.x, msg.y, msg.z)):
            self._refuse(msg, f"x/y/z {msg.x}/{msg.y}/{msg.z} not finite")
            return
        self.update(local=LocalPosition(now, msg.x, msg.y, msg.z))

    def _on_attitude(self, msg, now: float) -> None:
        if not math.isfinite(msg.yaw) or abs(msg.yaw) > 4 * math.pi:
            self._refuse(msg, f"yaw {msg.yaw} rad")
            return
        rate = math.degrees(msg.yawspeed) if math.isfinite(msg.yawspeed) else 0.0
        self.update(heading_deg=math.degrees(msg.yaw) % 360.0, yaw_rate_dps=rate, heading_time_s=now)

    def _on_home(self, msg, now: float) -> None:
        if not _on_globe(msg.latitude, msg.longitude):
            self._refuse(msg, f"lat/lon {msg.latitude}/{msg.longitude} (1e-7 deg) off the globe")
            return
        self._home_arrived()
        self.update(home=Home(now, msg.latitude / 1e7, msg.longitude / 1e7, msg.altitude / 1000.0))

    def _on_system_time(self, msg, now: float) -> None:
        if msg.time_unix_usec > 0:  # 0: the vehicle has no UNIX time (no GPS)
            self.clock.update(msg.time_unix_usec / 1e6, now)

    def _on_obstacle(self, msg, now: float) -> None:
        reading = ObstacleReading.from_msg(msg, self._state, now, self.clock.now(now))
        while True:
            try:
                self.obstacles.put_nowait(reading)
                return
            except queue.Full:
                try:
                    self.obstacles.get_nowait()
                    self.counters.obstacles_dropped += 1
                except queue.Empty:
                    pass
