"""MAVLink: the one place where pymavlink's process-wide settings are made.

Import `mavutil` and `mavlink` (the ardupilotmega dialect, MAVLink 2) from here,
never from pymavlink directly, so that MAVLINK20 is set before pymavlink reads it.
Constants shared by the companion and the emulator (ArduSub modes, mission
frames compared by meaning) live here too.
"""

from __future__ import annotations

import os

os.environ["MAVLINK20"] = "1"
os.environ.setdefault("MAVLINK_DIALECT", "ardupilotmega")

from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

mavutil.set_dialect("ardupilotmega")

# ArduSub custom modes (HEARTBEAT.custom_mode)
MODE_STABILIZE = 0
MODE_AUTO = 3
MODE_GUIDED = 4
MODE_POSHOLD = 16
MODE_MANUAL = 19
ARDUSUB_MODES = {
    "STABILIZE": MODE_STABILIZE,
    "AUTO": MODE_AUTO,
    "GUIDED": MODE_GUIDED,
    "POSHOLD": MODE_POSHOLD,
    "MANUAL": MODE_MANUAL,
}

COMPANION_COMPONENT = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER  # 191
AUTOPILOT_COMPONENT = mavlink.MAV_COMP_ID_AUTOPILOT1  # 1

# Mission frames by meaning: ArduPilot reports the non-INT number on download
# (3 for 6, 0 for 5, 10 for 11), so compare through this table.
_FRAME_MEANING = {
    mavlink.MAV_FRAME_GLOBAL: "global_msl",
    mavlink.MAV_FRAME_GLOBAL_INT: "global_msl",
    mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT: "global_relative",
    mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT: "global_relative",
    mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT: "global_terrain",
    mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT: "global_terrain",
}
SUPPORTED_MISSION_FRAMES = frozenset(_FRAME_MEANING)


def frame_meaning(frame: int) -> str | None:
    """What a mission frame number means, so that 3 and 6 compare equal.

    >>> frame_meaning(3) == frame_meaning(6), frame_meaning(1)
    (True, None)
    """
    return _FRAME_MEANING.get(frame)


def same_frame(a: int, b: int) -> bool:
    """Whether two mission frame numbers mean the same frame."""
    return a == b or (frame_meaning(a) is not None and frame_meaning(a) == frame_meaning(b))


def fish_tcp_port(fish_id: int, base: int = 5760) -> int:
    """ArduPilot SITL's port convention: instance i serves on 5760 + 10 * i.

    >>> fish_tcp_port(1), fish_tcp_port(3)
    (5760, 5780)
    """
    return base + 10 * (fish_id - 1)
