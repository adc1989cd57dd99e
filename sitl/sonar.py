"""The emulated sector sonar: exact ray casting through the grid, packed as OBSTACLE_DISTANCE.

Angle convention (the companion projects returns with the inverse of this)
-------------------------------------------------------------------------
OBSTACLE_DISTANCE is sent in ``MAV_FRAME_BODY_FRD``: angles are measured from
the vehicle's nose, positive clockwise (to the right, as seen from above).
Sector ``i`` (``0 <= i < sectors``) looks along

    relative bearing  = angle_offset + i * increment_f          (degrees)
    world bearing     = heading + relative bearing               (0 = north, 90 = east)

where ``angle_offset = -fov/2 + increment_f/2`` is the centre of sector 0 and
``increment_f = fov / sectors``, so the sectors cover the field of view
symmetrically about the nose. A return at distance ``d`` in sector ``i`` is at

    north = fish_north + d * cos(world bearing)
    east  = fish_east  + d * sin(world bearing)

``distances[i]`` is in centimetres: the range from the fish centre to the
boundary of the first blocked cell the sector's centre ray enters (obstacles,
charted or not, moving obstacles and the cells of the other fish);
``max_distance + 1`` means nothing within range; entries past ``sectors`` are
``UINT16_MAX`` (unused). Readings closer than ``min_distance`` are reported as
``min_distance``. Outside the grid is open water: nothing to see there.

Distances are rounded *up* to whole centimetres, so the return point
``fish + d * direction`` lies on the obstacle's face or less than 1 cm inside
the obstacle cell, never in the free cell before it: a reader that marks the
cell containing the return point (nudged by a hair along the beam for returns
exactly on a face) marks the right cell.

The traversal is `companion.rays.ray_walk` (Amanatides & Woo's voxel
traversal, shared with the companion's sonar mapping): it visits exactly the
cells the ray passes, in order, so the first blocked one gives the exact entry
distance. Where the ray passes exactly through a grid corner (a 45-degree beam
from a cell centre does), a blocked cell touching that corner counts as a hit:
a diagonal wall stops the beam as it stops a fish.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from companion.grid import GridSpec
from companion.mavlink import mavlink
from companion.rays import check_length, ray_capacity, ray_walk
from sitl.scenario import MAX_SECTORS, SonarConfig

UINT16_MAX = 65535
CM_SLACK = 1e-6  # float noise allowed when rounding a distance up to whole centimetres


def cast_ray(blocked: np.ndarray, row: float, col: float, bearing_rad: float, max_cells: float) -> float | None:
    """Distance, in cells, from ``(row, col)`` to the first blocked cell along a bearing.

    Parameters
    ----------
    blocked : 2-D bool array, True = blocked.
    row, col : fractional grid coordinates of the ray origin (cell centres at .5).
    bearing_rad : direction, 0 = north (towards row 0), pi/2 = east (rising col).
    max_cells : longest distance to look, in cells.

    Returns
    -------
    float or None
        The distance to the boundary of the first blocked cell entered (0.0 if
        the origin cell is blocked); None if nothing is within ``max_cells``.
        A ray through a corner shared with a blocked cell hits it.

    Examples
    --------
    >>> g = np.zeros((3, 5), bool); g[1, 3] = True
    >>> cast_ray(g, 1.5, 0.5, math.pi / 2, 10.0)          # east from the centre of (1, 0)
    2.5
    >>> cast_ray(g, 1.5, 0.5, -math.pi / 2, 10.0) is None   # west: off the grid, open water
    True
    >>> round(cast_ray(g, 2.5, 1.5, math.atan2(1, 1), 10.0), 6)  # north-east: grazes the corner of (1, 3)
    2.12132
    """
    check_length(max_cells)
    t = _cast(blocked, row, col, bearing_rad, max_cells)
    return None if math.isnan(t) else t


def warm_up() -> None:
    """Compile the sonar, or load it from numba's cache, before the clock starts: at the first ping it
    stopped the world for 0.3 s, 3 s of sim time at speedup 10."""
    _cast(np.zeros((1, 1), np.bool_), 0.5, 0.5, 0.0, 1.0)


@njit(cache=True)
def _cast(blocked, row, col, bearing_rad, max_cells):
    """`cast_ray`, compiled (every fish pings 24 beams five times a second); NaN for nothing in range."""
    cap = ray_capacity(max_cells)
    rr, rc, rt = np.empty(cap, np.int64), np.empty(cap, np.int64), np.empty(cap)
    n = ray_walk(row, col, bearing_rad, max_cells, rr, rc, rt)
    for k in range(n):
        r, c = rr[k], rc[k]
        if _blocked(blocked, r, c):
            return rt[k]
        if k > 0 and r != rr[k - 1] and c != rc[k - 1]:  # through a corner
            if _blocked(blocked, rr[k - 1], c) or _blocked(blocked, r, rc[k - 1]):
                return rt[k]
    return math.nan


@njit(cache=True)
def _blocked(blocked, r, c):
    """Whether a cell is blocked; off the grid is open water."""
    return 0 <= r < blocked.shape[0] and 0 <= c < blocked.shape[1] and blocked[r, c]


@dataclass(frozen=True)
class SectorGeometry:
    """The OBSTACLE_DISTANCE angle fields of a sonar configuration.

    >>> g = SectorGeometry.of(SonarConfig(fov_deg=120.0, sectors=24))
    >>> g.increment_deg, g.angle_offset_deg, g.bearing_deg(0), g.bearing_deg(23)
    (5.0, -57.5, -57.5, 57.5)
    """

    sectors: int
    increment_deg: float
    angle_offset_deg: float

    @classmethod
    def of(cls, cfg: SonarConfig) -> SectorGeometry:
        inc = cfg.fov_deg / cfg.sectors
        return cls(cfg.sectors, inc, -cfg.fov_deg / 2 + inc / 2)

    def bearing_deg(self, sector: int) -> float:
        """Centre bearing of a sector relative to the nose, clockwise positive."""
        return self.angle_offset_deg + sector * self.increment_deg


def scan(blocked: np.ndarray, grid: GridSpec, north_m: float, east_m: float, heading_deg: float, cfg: SonarConfig) -> list[int]:
    """The 72 ``distances`` (cm) of one sonar ping from a fish at (north, east) with a heading.

    Examples
    --------
    A fish at the centre of cell (1, 0) looking east, one obstacle at (1, 3):
    the four sectors whose rays stay in row 1 see its west face 2.5 m away.

    >>> g = GridSpec(rows=3, cols=5, cell_m=1.0, origin_lat=0.0, origin_lon=0.0)
    >>> blocked = np.zeros((3, 5), bool); blocked[1, 3] = True
    >>> d = scan(blocked, g, *g.cell_center_ne((1, 0)), 90.0, SonarConfig(range_m=5.0, fov_deg=120.0, sectors=24))
    >>> d[9:15], d[0], d[24]
    ([501, 253, 251, 251, 253, 501], 501, 65535)
    """
    geom = SectorGeometry.of(cfg)
    row, col = grid.ne_to_rc(north_m, east_m)
    max_cm = round(cfg.range_m * 100)
    min_cm = round(cfg.min_m * 100)
    out = [UINT16_MAX] * MAX_SECTORS
    for i in range(geom.sectors):
        t = cast_ray(blocked, row, col, math.radians(heading_deg + geom.bearing_deg(i)), cfg.range_m / grid.cell_m)
        d_cm = max_cm + 1 if t is None else math.ceil(t * grid.cell_m * 100 - CM_SLACK)
        out[i] = max(min_cm, min(d_cm, max_cm + 1))
    return out


def obstacle_distance_message(distances: list[int], cfg: SonarConfig, time_usec: int) -> mavlink.MAVLink_obstacle_distance_message:
    """Pack one ping as OBSTACLE_DISTANCE (id 330) in MAV_FRAME_BODY_FRD."""
    geom = SectorGeometry.of(cfg)
    return mavlink.MAVLink_obstacle_distance_message(
        time_usec=time_usec,
        sensor_type=mavlink.MAV_DISTANCE_SENSOR_ULTRASOUND,
        distances=distances,
        increment=min(255, max(1, round(geom.increment_deg))),
        min_distance=round(cfg.min_m * 100),
        max_distance=round(cfg.range_m * 100),
        increment_f=geom.increment_deg,
        angle_offset=geom.angle_offset_deg,
        frame=mavlink.MAV_FRAME_BODY_FRD,
    )
