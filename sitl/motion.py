"""How an emulated fish moves: its pose, and the guidance that swims it along a straight segment.

Guidance: pure pursuit on the current segment (aim ``lookahead`` ahead of the
projection of the fish onto the segment from the previous waypoint), heading
turned at most ``turn_rate_dps``, speed ``cruise * cos(heading error)^2``
(0 beyond 90 degrees), so the fish turns nearly on the spot at a corner instead
of swinging wide: the planner's segments are collision-free only along the
straight line. Depth changes at most ``VERTICAL_SPEED_MPS``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

VERTICAL_SPEED_MPS = 0.5


@dataclass
class Pose:
    """Where a fish is: metres from the grid's north-west corner, depth down, heading clockwise from north."""

    north_m: float
    east_m: float
    depth_m: float
    heading_deg: float
    speed_mps: float = 0.0
    yaw_rate_dps: float = 0.0

    @property
    def ne(self) -> tuple[float, float]:
        return self.north_m, self.east_m

    def velocity_ne(self) -> tuple[float, float]:
        """The velocity north and east (m/s): the fish moves along its heading.

        >>> Pose(0.0, 0.0, 0.0, 90.0, speed_mps=2.0).velocity_ne()[1]
        2.0
        """
        h = math.radians(self.heading_deg)
        return self.speed_mps * math.cos(h), self.speed_mps * math.sin(h)

    def stop(self) -> None:
        self.speed_mps = self.yaw_rate_dps = 0.0


def wrap180(deg: float) -> float:
    """An angle in [-180, 180).

    >>> wrap180(190.0), wrap180(-180.0)
    (-170.0, -180.0)
    """
    return (deg + 180.0) % 360.0 - 180.0


def aim_point(pos: tuple[float, float], origin: tuple[float, float], target: tuple[float, float],
              lookahead_m: float) -> tuple[float, float]:
    """The pure-pursuit aim: ``lookahead_m`` past the projection of ``pos`` on origin->target, clamped to target.

    >>> aim_point((0.5, 1.0), (0.0, 0.0), (0.0, 4.0), 1.0)
    (0.0, 2.0)
    >>> aim_point((0.0, 3.8), (0.0, 0.0), (0.0, 4.0), 1.0)
    (0.0, 4.0)
    """
    dn, de = target[0] - origin[0], target[1] - origin[1]
    length = math.hypot(dn, de)
    if length < 1e-9:
        return target
    un, ue = dn / length, de / length
    s = (pos[0] - origin[0]) * un + (pos[1] - origin[1]) * ue
    s = min(max(s, 0.0) + lookahead_m, length)
    return origin[0] + un * s, origin[1] + ue * s


def steer(pose: Pose, aim: tuple[float, float], cruise_mps: float, turn_rate_dps: float, dt: float) -> None:
    """Turn towards ``aim`` at most ``turn_rate_dps`` and move ``dt`` seconds, slowing with the heading error."""
    dn, de = aim[0] - pose.north_m, aim[1] - pose.east_m
    desired = math.degrees(math.atan2(de, dn))
    err = wrap180(desired - pose.heading_deg)
    turn = max(-turn_rate_dps * dt, min(turn_rate_dps * dt, err))
    pose.heading_deg = (pose.heading_deg + turn) % 360.0
    pose.yaw_rate_dps = turn / dt
    residual = math.radians(err - turn)
    speed = cruise_mps * max(0.0, math.cos(residual)) ** 2
    pose.speed_mps = min(speed, math.hypot(dn, de) / dt)
    h = math.radians(pose.heading_deg)
    pose.north_m += pose.speed_mps * math.cos(h) * dt
    pose.east_m += pose.speed_mps * math.sin(h) * dt


def dive(pose: Pose, target_depth_m: float, dt: float) -> None:
    """Change depth towards ``target_depth_m`` by at most ``VERTICAL_SPEED_MPS * dt``."""
    dz = target_depth_m - pose.depth_m
    pose.depth_m += max(-VERTICAL_SPEED_MPS * dt, min(VERTICAL_SPEED_MPS * dt, dz))


@dataclass
class Guidance:
    """A fish's segment-following settings, the ones ArduSub exposes as WPNAV_SPEED, ATC_RAT_YAW_MAX, WPNAV_RADIUS."""

    cruise_mps: float
    turn_rate_dps: float
    acceptance_m: float  # a waypoint is reached within this distance
    lookahead_m: float

    def follow(self, pose: Pose, origin: tuple[float, float], target: tuple[float, float], depth_m: float,
               dt: float) -> bool:
        """Swim ``dt`` seconds along origin->target towards ``depth_m``; True once within ``acceptance_m`` of target.

        >>> g = Guidance(cruise_mps=1.0, turn_rate_dps=90.0, acceptance_m=0.25, lookahead_m=0.5)
        >>> pose = Pose(0.0, 0.0, 0.0, 0.0)
        >>> [g.follow(pose, (0.0, 0.0), (1.0, 0.0), 0.0, 0.5) for _ in range(2)], pose.ne
        ([False, True], (1.0, 0.0))
        """
        steer(pose, aim_point(pose.ne, origin, target, self.lookahead_m), self.cruise_mps, self.turn_rate_dps, dt)
        dive(pose, depth_m, dt)
        return math.hypot(target[0] - pose.north_m, target[1] - pose.east_m) <= self.acceptance_m
