"""The messages a fish streams or sends on request, built from its state the way ArduSub fills them.

`build` makes one message by id from a `sitl.vehicle.Vehicle`, or None when the
vehicle cannot send it yet: before the EKF origin is set there is no
LOCAL_POSITION_NED and no HOME_POSITION, and GLOBAL_POSITION_INT carries
lat = lon = 0. Which messages are due when is `sitl.streams`' business.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

from companion.mavlink import ARDUSUB_MODES, MODE_AUTO, mavlink
from sitl.motion import wrap180
from sitl.sonar import obstacle_distance_message, scan

if TYPE_CHECKING:
    from sitl.vehicle import Vehicle

M = mavlink
ARDUPILOT_VERSION = (4 << 24) | (7 << 16) | (0 << 8) | 0  # 4.7.0 dev
GUIDED_MODES = (MODE_AUTO, ARDUSUB_MODES["GUIDED"], ARDUSUB_MODES["POSHOLD"])


def can_build(msg_id: int) -> bool:
    return msg_id in _BUILDERS


def build(v: Vehicle, msg_id: int, obstacles: Callable[[], np.ndarray] | None = None):
    """One message by id, or None if it cannot be sent now (e.g. no position yet).

    ``obstacles()`` gives the grid the sonar sees; only OBSTACLE_DISTANCE needs it.
    """
    builder = _BUILDERS.get(msg_id)
    if builder is None:
        return None
    if msg_id == M.MAVLINK_MSG_ID_OBSTACLE_DISTANCE:
        return builder(v, obstacles)
    return builder(v)


def heartbeat(v: Vehicle):
    base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | M.MAV_MODE_FLAG_STABILIZE_ENABLED
    if v.mode in GUIDED_MODES:
        base |= M.MAV_MODE_FLAG_GUIDED_ENABLED
    if v.armed:
        base |= M.MAV_MODE_FLAG_SAFETY_ARMED
    status = M.MAV_STATE_ACTIVE if v.armed else M.MAV_STATE_STANDBY
    return M.MAVLink_heartbeat_message(M.MAV_TYPE_SUBMARINE, M.MAV_AUTOPILOT_ARDUPILOTMEGA, base, v.mode, status, 3)


def sys_status(v: Vehicle):
    sensors = (M.MAV_SYS_STATUS_SENSOR_3D_GYRO | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL | M.MAV_SYS_STATUS_SENSOR_3D_MAG
               | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | M.MAV_SYS_STATUS_SENSOR_GPS)
    # never breached (the emulator does not enforce a fence): ground stations warn of a breach without the bit
    health = sensors | M.MAV_SYS_STATUS_GEOFENCE | (M.MAV_SYS_STATUS_AHRS if v.ekf_ready else 0)
    return M.MAVLink_sys_status_message(sensors | M.MAV_SYS_STATUS_AHRS, sensors | M.MAV_SYS_STATUS_AHRS, health,
                                        100, 16000, -1, 100, 0, 0, 0, 0, 0, 0)


def system_time(v: Vehicle):
    return M.MAVLink_system_time_message(v.unix_usec, v.time_boot_ms)


def global_position(v: Vehicle):
    lat, lon = v.grid.ne_to_latlon(*v.reported_ne) if v.ekf_ready else (0.0, 0.0)
    vn, ve = v.pose.velocity_ne()
    alt_mm = round(-v.pose.depth_m * 1000)
    return M.MAVLink_global_position_int_message(
        v.time_boot_ms, round(lat * 1e7), round(lon * 1e7), alt_mm, alt_mm,
        round(vn * 100), round(ve * 100), 0, round(v.pose.heading_deg * 100) % 36000,
    )


def local_position(v: Vehicle):
    if not v.ekf_ready:
        return None
    vn, ve = v.pose.velocity_ne()
    north, east = v.reported_ne
    return M.MAVLink_local_position_ned_message(
        v.time_boot_ms, north - v.home_ne[0], east - v.home_ne[1], v.pose.depth_m, vn, ve, 0.0,
    )


def attitude(v: Vehicle):
    yaw = math.radians(wrap180(v.pose.heading_deg))
    return M.MAVLink_attitude_message(v.time_boot_ms, 0.0, 0.0, yaw, 0.0, 0.0, math.radians(v.pose.yaw_rate_dps))


def mission_current(v: Vehicle):
    """MISSION_CURRENT: the item being flown, the mission's size and state (the run's MAVLink state)."""
    n = len(v.mission.items)
    state = M.MISSION_STATE_NO_MISSION if n < 2 else v.run.value
    return M.MAVLink_mission_current_message(v.mission.current_seq, n - 1, state, int(v.mode == MODE_AUTO))


def home_position(v: Vehicle):
    if not v.ekf_ready:
        return None
    home = v.mission.home
    return M.MAVLink_home_position_message(home.x, home.y, 0, 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0],
                                           0.0, 0.0, 0.0, v.unix_usec)


def obstacle_distance(v: Vehicle, obstacles: Callable[[], np.ndarray]):
    distances = scan(obstacles(), v.grid, v.pose.north_m, v.pose.east_m, v.pose.heading_deg, v.sonar)
    return obstacle_distance_message(distances, v.sonar, v.unix_usec)


def autopilot_version(v: Vehicle):
    caps = (M.MAV_PROTOCOL_CAPABILITY_MISSION_INT | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
            | M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
            | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | M.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE)  # ground stations ask
    return M.MAVLink_autopilot_version_message(caps, ARDUPILOT_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8,
                                               0, 0, v.id, [0] * 18)


_BUILDERS = {
    M.MAVLINK_MSG_ID_HEARTBEAT: heartbeat,
    M.MAVLINK_MSG_ID_SYS_STATUS: sys_status,
    M.MAVLINK_MSG_ID_SYSTEM_TIME: system_time,
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: global_position,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: local_position,
    M.MAVLINK_MSG_ID_ATTITUDE: attitude,
    M.MAVLINK_MSG_ID_MISSION_CURRENT: mission_current,
    M.MAVLINK_MSG_ID_HOME_POSITION: home_position,
    M.MAVLINK_MSG_ID_OBSTACLE_DISTANCE: obstacle_distance,
    M.MAVLINK_MSG_ID_AUTOPILOT_VERSION: autopilot_version,
}
