"""Chart + sonar evidence -> the grid a fish plans on.

Each cell holds a log-odds of being blocked. A sonar return adds `HIT` to the
cell where the beam stopped and `MISS` to every cell the beam crossed before
it; a cell counts as blocked once its log-odds reaches `BLOCKED_AT`. So one
stray return (+0.9) does not wall off a corridor, two do; and a cell that a
moving obstacle left is cleared again by a few beams that pass through it
(3.0 clamps to below 1.5 after four misses). Charted cells are blocked
whatever the sonar says: the chart is the static truth the operator gave.

Sonar encoding (OBSTACLE_DISTANCE in MAV_FRAME_BODY_FRD, SPEC section 5;
the emulator's `sitl.sonar` documents the same convention): sector i looks
along ``heading + angle_offset + i * increment`` degrees (clockwise from
north), ``distances`` in cm, ``max_distance + 1`` = nothing within range
(the whole beam is seen free), ``UINT16_MAX`` = sector unused, readings below
``min_distance`` carry no range and are skipped.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from companion.grid import Cell, GridSpec, ray_cells

HIT = 0.9
MISS = -0.4
BLOCKED_AT = 1.5
LOGODDS_MIN, LOGODDS_MAX = -2.0, 3.0
UINT16_MAX = 65535
MAX_SECTORS = 72


class BadScan(ValueError):
    """An OBSTACLE_DISTANCE whose fields cannot describe a scan (zero increment, NaN angle, ...)."""


@dataclass(frozen=True)
class Scan:
    """One decoded sonar ping: beam bearings (deg, world frame) and ranges (m; None = nothing seen)."""

    bearings_deg: tuple[float, ...]
    ranges_m: tuple[float | None, ...]
    max_range_m: float

    @classmethod
    def from_obstacle_distance(cls, msg, heading_deg: float) -> Scan:
        """Decode an OBSTACLE_DISTANCE message for a vehicle with the given heading.

        Raises
        ------
        BadScan
            When the angles or limits cannot be used; the message says which field.
        """
        inc = float(getattr(msg, "increment_f", 0.0) or 0.0) or float(msg.increment)
        offset = float(getattr(msg, "angle_offset", 0.0))
        lo_cm, hi_cm = int(msg.min_distance), int(msg.max_distance)
        if not math.isfinite(inc) or inc <= 0.0 or inc > 360.0:
            raise BadScan(f"OBSTACLE_DISTANCE increment {inc!r} deg is not in (0, 360]")
        if not math.isfinite(offset) or abs(offset) > 360.0:
            raise BadScan(f"OBSTACLE_DISTANCE angle_offset {offset!r} is not a finite angle")
        if not math.isfinite(heading_deg):
            raise BadScan(f"vehicle heading {heading_deg!r} is not finite")
        if hi_cm <= 0 or lo_cm >= hi_cm:
            raise BadScan(f"OBSTACLE_DISTANCE min/max_distance {lo_cm}/{hi_cm} cm make no range")
        bearings, ranges = [], []
        for i, d in enumerate(list(msg.distances)[:MAX_SECTORS]):
            if d == UINT16_MAX:
                continue
            bearings.append(heading_deg + offset + i * inc)
            if d > hi_cm:
                ranges.append(None)
            elif d < lo_cm or d == 0:
                bearings.pop()  # too close to measure: no information about the beam
            else:
                ranges.append(d / 100.0)
        return cls(tuple(bearings), tuple(ranges), hi_cm / 100.0)


@dataclass
class Change:
    """Cells that became blocked or free with one update."""

    blocked: set[Cell] = field(default_factory=set)
    cleared: set[Cell] = field(default_factory=set)

    def __bool__(self) -> bool:
        return bool(self.blocked or self.cleared)


class WorldView:
    """One fish's belief about the water: the chart plus accumulated sonar evidence."""

    def __init__(self, spec: GridSpec, chart: np.ndarray | None = None):
        if chart is not None and chart.shape != spec.shape:
            raise ValueError(f"chart is {chart.shape[0]} x {chart.shape[1]}, the grid is {spec.rows} x {spec.cols}")
        self.spec = spec
        self.chart = np.zeros(spec.shape, bool) if chart is None else np.asarray(chart, bool).copy()
        self.logodds = np.zeros(spec.shape)
        self._blocked = self.chart.copy()

    @property
    def blocked(self) -> np.ndarray:
        """The grid to plan on (True = blocked). Do not modify."""
        return self._blocked

    def sonar_blocked(self) -> set[Cell]:
        """Cells blocked by evidence that the chart does not have."""
        rr, cc = np.nonzero(self._blocked & ~self.chart)
        return set(zip(rr.tolist(), cc.tolist()))

    def integrate(self, scan: Scan, north_m: float, east_m: float, ignore: set[Cell] = frozenset()) -> Change:
        """Add one scan taken at (north, east); ``ignore`` holds cells to leave alone (other fish)."""
        row, col = self.spec.ne_to_rc(north_m, east_m)
        own = (math.floor(row), math.floor(col))
        delta: dict[Cell, float] = {}
        for bearing, rng in zip(scan.bearings_deg, scan.ranges_m):
            length = (scan.max_range_m if rng is None else rng) / self.spec.cell_m
            hit_at = None if rng is None else length
            for cell, t in ray_cells(row, col, math.radians(bearing), length + 1e-6):
                if hit_at is not None and t >= hit_at - 1e-6:
                    break
                if cell != own:
                    delta[cell] = min(delta.get(cell, 0.0), MISS)
            if hit_at is not None:
                end = _cell_beyond(row, col, bearing, hit_at)
                if end != own:
                    delta[end] = HIT  # a hit outweighs a miss from another beam of the same ping
        return self._apply(delta, ignore | {own})

    def add_reported(self, cells, ignore: set[Cell] = frozenset()) -> Change:
        """Merge obstacle cells another fish reported (each counts as a confirmed hit)."""
        return self._apply({tuple(c): BLOCKED_AT for c in cells}, ignore)

    def _apply(self, delta: dict[Cell, float], ignore) -> Change:
        change = Change()
        for cell, d in delta.items():
            r, c = cell
            if not (0 <= r < self.spec.rows and 0 <= c < self.spec.cols) or cell in ignore or self.chart[r, c]:
                continue
            before = self._blocked[r, c]
            self.logodds[r, c] = min(max(self.logodds[r, c] + d, LOGODDS_MIN), LOGODDS_MAX)
            now = self.logodds[r, c] >= BLOCKED_AT
            if now != before:
                self._blocked[r, c] = now
                (change.blocked if now else change.cleared).add(cell)
        return change


def _cell_beyond(row: float, col: float, bearing_deg: float, dist_cells: float) -> Cell:
    """The cell just past a return: the beam stops at the boundary of the blocked cell."""
    b = math.radians(bearing_deg)
    d = dist_cells + 1e-3
    return math.floor(row - d * math.cos(b)), math.floor(col + d * math.sin(b))
