"""What the link knows about its vehicle, as frozen values: the `VehicleState` snapshot and its parts.

Times are local monotonic seconds of receipt; positions are in SI units.
"""

from __future__ import annotations

from dataclasses import dataclass

POSITION_STALE_S = 2.0
"""A position older than this does not make the position valid."""


@dataclass(frozen=True)
class Heartbeat:
    """The vehicle's last HEARTBEAT; ``time_s`` is local monotonic time of receipt."""

    time_s: float
    armed: bool
    base_mode: int
    custom_mode: int
    system_status: int
    mav_type: int


@dataclass(frozen=True)
class GlobalPosition:
    """GLOBAL_POSITION_INT in SI units; ``depth_m`` is positive below home (ArduSub's surface)."""

    time_s: float
    lat: float
    lon: float
    depth_m: float
    alt_msl_m: float
    heading_deg: float | None
    vn_mps: float
    ve_mps: float
    vd_mps: float

    @classmethod
    def from_msg(cls, msg, time_s: float) -> GlobalPosition:
        return cls(
            time_s=time_s,
            lat=msg.lat / 1e7,
            lon=msg.lon / 1e7,
            depth_m=-msg.relative_alt / 1000.0,
            alt_msl_m=msg.alt / 1000.0,
            heading_deg=None if msg.hdg == 65535 else msg.hdg / 100.0,
            vn_mps=msg.vx / 100.0,
            ve_mps=msg.vy / 100.0,
            vd_mps=msg.vz / 100.0,
        )


@dataclass(frozen=True)
class LocalPosition:
    """LOCAL_POSITION_NED: metres from the EKF origin, north/east/down."""

    time_s: float
    north_m: float
    east_m: float
    down_m: float


@dataclass(frozen=True)
class Home:
    """HOME_POSITION: latitude/longitude in degrees, altitude above mean sea level in metres."""

    time_s: float
    lat: float
    lon: float
    alt_msl_m: float


@dataclass(frozen=True)
class VehicleState:
    """A snapshot of what the link knows about its vehicle; times are local monotonic seconds."""

    sysid: int
    heartbeat: Heartbeat | None = None
    position: GlobalPosition | None = None
    local: LocalPosition | None = None
    heading_deg: float | None = None
    yaw_rate_dps: float = 0.0  # from ATTITUDE.yawspeed; vehicle-clock degrees per second
    heading_time_s: float | None = None  # local monotonic time of the last ATTITUDE
    home: Home | None = None
    mission_current: int | None = None
    mission_total: int | None = None  # MISSION_CURRENT.total: it changes when the mission is replaced
    last_reached: int | None = None
    last_heard: float | None = None

    @property
    def armed(self) -> bool:
        return self.heartbeat is not None and self.heartbeat.armed

    @property
    def custom_mode(self) -> int | None:
        return None if self.heartbeat is None else self.heartbeat.custom_mode

    def position_valid_at(self, now: float) -> bool:
        """Whether the position can be trusted: home known and a position newer than `POSITION_STALE_S`.

        ArduSub sends no HOME_POSITION until its EKF has an origin (about 40 s in
        SITL), so home is the gate; a fresh GLOBAL_POSITION_INT (or, failing
        that, LOCAL_POSITION_NED) shows positions are still arriving.
        """
        if self.home is None:
            return False
        times = [p.time_s for p in (self.position, self.local) if p is not None]
        return bool(times) and now - max(times) <= POSITION_STALE_S


@dataclass(frozen=True)
class ObstacleReading:
    """One OBSTACLE_DISTANCE with the pose the vehicle had when it arrived.

    ``distances_cm`` as sent: ``max_distance_cm + 1`` is "nothing seen",
    65535 an unused sector. Sector i points ``angle_offset_deg + i * increment_deg``
    from the vehicle's heading (MAV_FRAME_BODY_FRD).
    """

    time_s: float
    fleet_time_s: float | None
    time_usec: int
    frame: int
    distances_cm: tuple[int, ...]
    increment_deg: float
    angle_offset_deg: float
    min_distance_cm: int
    max_distance_cm: int
    position: GlobalPosition | None
    local: LocalPosition | None
    heading_deg: float | None
    yaw_rate_dps: float = 0.0
    heading_time_s: float | None = None

    @classmethod
    def from_msg(cls, msg, state: VehicleState, time_s: float, fleet_time_s: float | None) -> ObstacleReading:
        return cls(
            time_s=time_s,
            fleet_time_s=fleet_time_s,
            time_usec=msg.time_usec,
            frame=msg.frame,
            distances_cm=tuple(msg.distances),
            increment_deg=msg.increment_f if msg.increment_f > 0 else float(msg.increment),
            angle_offset_deg=msg.angle_offset,
            min_distance_cm=msg.min_distance,
            max_distance_cm=msg.max_distance,
            position=state.position,
            local=state.local,
            heading_deg=state.heading_deg,
            yaw_rate_dps=state.yaw_rate_dps,
            heading_time_s=state.heading_time_s,
        )


@dataclass(frozen=True)
class LinkEvent:
    """A change of the link: ``kind`` is "connected" (first heartbeat), "lost" or "back"."""

    kind: str
    time_s: float
