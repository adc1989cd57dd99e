"""Chart + sonar evidence -> the grid a fish plans on.

Each cell holds a log-odds of being blocked. A sonar return adds `HIT` to the
cell where the beam stopped and `MISS` to every cell the beam crossed before
it; a cell becomes blocked once its log-odds reaches `BLOCKED_AT` and free
again only when it falls below `CLEAR_AT` (hysteresis: a wall just found does
not flicker free with the next stray beam). So one stray return (+0.9) does not
wall off a corridor, two do; and a cell that a moving obstacle left is cleared
again by a few beams that pass through it (1.8 after two hits falls below 0.7
after three misses, 3.0 after six). A beam that only grazes a cell, crossing
less than `GRAZE_CELLS` of it, adds no miss there: with the pose a position
message old, a beam that really stopped at the diagonal neighbour, or slipped
past a corner, may seem to cross its edge. Charted cells are blocked whatever
the sonar says: the chart is the static truth the operator gave.

Sonar encoding (OBSTACLE_DISTANCE in MAV_FRAME_BODY_FRD, SPEC section 5;
the emulator's `sitl.sonar` documents the same convention): sector i looks
along ``heading + angle_offset + i * increment`` degrees (clockwise from
north), ``distances`` in cm, ``max_distance + 1`` = nothing within range
(the whole beam is seen free), ``UINT16_MAX`` = sector unused, readings below
``min_distance`` carry no range and are skipped.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from companion.grid import Cell, GridSpec, ray_cells

HIT = 0.9
MISS = -0.4
BLOCKED_AT = 1.5
CLEAR_AT = 0.7
GRAZE_CELLS = 0.3  # a beam crossing less of a cell than this tells nothing about it
LOGODDS_MIN, LOGODDS_MAX = -2.0, 3.0
UINT16_MAX = 65535
MAX_SECTORS = 72
EXPLAIN_RADIUS_CELLS = 0.3
CHANGE_MEMORY = 512  # blocked/cleared transitions kept for motion estimates
MOVING_WINDOW_S = 6.0  # fleet-clock seconds of transitions a motion estimate uses
PREDICT_HORIZON_S = 15.0  # how far ahead a moving obstacle's path is reserved


class BadScan(ValueError):
    """An OBSTACLE_DISTANCE whose fields cannot describe a scan (zero increment, NaN angle, ...)."""


@dataclass(frozen=True)
class Scan:
    """One decoded sonar ping: beam bearings (deg, world frame) and ranges (m; None = nothing seen)."""

    bearings_deg: tuple[float, ...]
    ranges_m: tuple[float | None, ...]
    max_range_m: float

    @classmethod
    def from_reading(cls, r) -> Scan:
        """Decode a `companion.mavlink.link.ObstacleReading` (OBSTACLE_DISTANCE with the pose it came with)."""
        return cls.decode(r.distances_cm, r.increment_deg, r.angle_offset_deg, r.min_distance_cm,
                          r.max_distance_cm, r.heading_deg)

    @classmethod
    def decode(cls, distances, increment_deg: float, angle_offset_deg: float, min_cm: int, max_cm: int,
               heading_deg: float) -> Scan:
        """Decode the fields of an OBSTACLE_DISTANCE for a vehicle with the given heading.

        Raises
        ------
        BadScan
            When the angles or limits cannot be used; the message says which field.
        """
        inc, offset = float(increment_deg), float(angle_offset_deg)
        lo_cm, hi_cm = int(min_cm), int(max_cm)
        if not math.isfinite(inc) or inc <= 0.0 or inc > 360.0:
            raise BadScan(f"OBSTACLE_DISTANCE increment {inc!r} deg is not in (0, 360]")
        if not math.isfinite(offset) or abs(offset) > 360.0:
            raise BadScan(f"OBSTACLE_DISTANCE angle_offset {offset!r} is not a finite angle")
        if not math.isfinite(heading_deg):
            raise BadScan(f"vehicle heading {heading_deg!r} is not finite")
        if hi_cm <= 0 or lo_cm >= hi_cm:
            raise BadScan(f"OBSTACLE_DISTANCE min/max_distance {lo_cm}/{hi_cm} cm make no range")
        bearings, ranges = [], []
        for i, d in enumerate(list(distances)[:MAX_SECTORS]):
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
        self.seen_at: dict[Cell, float] = {}  # uncharted cell -> when it last became blocked
        self.changes: deque[tuple[float, Cell, bool]] = deque(maxlen=CHANGE_MEMORY)  # (t, cell, blocked)

    @property
    def blocked(self) -> np.ndarray:
        """The grid to plan on (True = blocked). Do not modify."""
        return self._blocked

    def planning_grid(self, now: float, recent_s: float, berth: int = 1) -> np.ndarray:
        """The blocked grid with every uncharted cell that became blocked within ``recent_s`` grown by ``berth`` cells.

        A newly seen obstacle may be a moving one: keeping a cell's berth from it
        until it has proven still gives the fish room when it steps aside. The
        caller falls back to `blocked` when the margin seals the way.
        """
        grid = self._blocked.copy()
        rows, cols = self.spec.shape
        for (r, c), t in self.seen_at.items():
            if now - t <= recent_s and self._blocked[r, c]:
                grid[max(r - berth, 0):min(r + berth + 1, rows), max(c - berth, 0):min(c + berth + 1, cols)] = True
        return grid

    def moving_obstacles(self, now: float, window_s: float = MOVING_WINDOW_S) -> list[tuple[tuple[float, float], tuple[float, float]]]:
        """Obstacles that move: ``((row, col), (v_row, v_col))`` in cells and cells per second.

        A group of uncharted cells (each within two cells of another) that became
        blocked at different times within ``window_s``, and among which a cell
        became free again, is one obstacle moving: a wall found bit by bit as the
        fish swims past is never seen to clear. Its velocity is the least-squares
        slope of its cells' onset times; its position the latest onset.
        """
        recent = [(t, c, b) for t, c, b in self.changes if now - t <= window_s]
        groups: list[list[tuple[float, Cell, bool]]] = []
        for ev in recent:
            near = [g for g in groups if any(max(abs(ev[1][0] - o[1][0]), abs(ev[1][1] - o[1][1])) <= 2 for o in g)]
            merged = [ev] + [e for g in near for e in g]
            groups = [g for g in groups if g not in near] + [merged]
        out = []
        for g in groups:
            onsets = sorted((t, c) for t, c, b in g if b)
            if not any(not b for _, _, b in g) or len({c for _, c in onsets}) < 2:
                continue
            ts = np.array([t for t, _ in onsets])
            if ts[-1] - ts[0] < 0.5:
                continue
            rc = np.array([c for _, c in onsets], float) + 0.5
            v = np.polyfit(ts - ts[-1], rc, 1)[0]
            if 0.05 <= math.hypot(*v) <= 5.0:
                out.append(((float(rc[-1][0]), float(rc[-1][1])), (float(v[0]), float(v[1]))))
        return out

    def predicted_reservations(self, now: float, horizon_s: float = PREDICT_HORIZON_S) -> list[tuple[Cell, float, float]]:
        """Where the moving obstacles will be: (cell, t_from, t_to) with a one-cell berth, for space-time planning."""
        out = []
        for (r, c), (vr, vc) in self.moving_obstacles(now):
            speed = math.hypot(vr, vc)
            dt = 0.5 / speed  # half a cell per step
            dwell = 1.0 / speed
            t = 0.0
            while t <= horizon_s:
                pr, pc = r + vr * t, c + vc * t
                cell = (math.floor(pr), math.floor(pc))
                if not self.spec.contains(cell) and not self.spec.contains((math.floor(r), math.floor(c))):
                    break
                for dr in (-1, 0, 1):
                    for dc in (-1, 0, 1):
                        out.append(((cell[0] + dr, cell[1] + dc), now + t - dwell, now + t + dwell))
                t += dt
        return out

    def sonar_blocked(self) -> set[Cell]:
        """Cells blocked by evidence that the chart does not have."""
        rr, cc = np.nonzero(self._blocked & ~self.chart)
        return set(zip(rr.tolist(), cc.tolist()))

    def integrate(self, scan: Scan, north_m: float, east_m: float, ignore: set[Cell] = frozenset(),
                  now: float = 0.0) -> Change:
        """Add one scan taken at (north, east); ``ignore`` holds cells to leave alone (other fish)."""
        row, col = self.spec.ne_to_rc(north_m, east_m)
        own = (math.floor(row), math.floor(col))
        delta: dict[Cell, float] = {}
        for bearing, rng in zip(scan.bearings_deg, scan.ranges_m):
            length = (scan.max_range_m if rng is None else rng) / self.spec.cell_m
            hit_at = None if rng is None else length
            crossed = [(cell, t) for cell, t in ray_cells(row, col, math.radians(bearing), length + 1e-6)
                       if hit_at is None or t < hit_at - 1e-6]
            ends = [t for _, t in crossed[1:]] + [length]
            for (cell, t), t_out in zip(crossed, ends):
                if cell != own and t_out - t >= GRAZE_CELLS and delta.get(cell) != HIT:
                    delta[cell] = MISS  # a hit outweighs a miss from another beam of the same ping
            if hit_at is not None:
                end = self._hit_cell(row, col, bearing, hit_at)
                if end is not None and end != own:
                    delta[end] = HIT
        return self._apply(delta, ignore | {own}, now)

    def _hit_cell(self, row: float, col: float, bearing_deg: float, dist_cells: float) -> Cell | None:
        """The cell a return came from; None when a charted cell explains it.

        The beam stops on the boundary of the blocked cell (ranges are whole
        centimetres, and the pose is up to one position message old), and a beam
        through a corner stops at a side cell it only touches. So a charted cell
        within `EXPLAIN_RADIUS_CELLS` of the hit point explains the echo (no new
        evidence); otherwise the echo belongs to the cell the beam was entering.
        """
        b = math.radians(bearing_deg)
        pr, pc = row - dist_cells * math.cos(b), col + dist_cells * math.sin(b)
        rad = EXPLAIN_RADIUS_CELLS
        for r in range(math.floor(pr - rad), math.floor(pr + rad) + 1):
            for c in range(math.floor(pc - rad), math.floor(pc + rad) + 1):
                if not (0 <= r < self.spec.rows and 0 <= c < self.spec.cols) or not self.chart[r, c]:
                    continue
                dr = max(r - pr, 0.0, pr - (r + 1))
                dc = max(c - pc, 0.0, pc - (c + 1))
                if math.hypot(dr, dc) <= rad:
                    return None
        d = dist_cells + 0.02
        return math.floor(row - d * math.cos(b)), math.floor(col + d * math.sin(b))

    def add_reported(self, cells, ignore: set[Cell] = frozenset(), now: float = 0.0, cleared=()) -> Change:
        """Merge another fish's report: its new obstacle cells count as a confirmed hit each, and
        the cells it saw clear again drop below the threshold here too (the newest sighting wins)."""
        delta = {tuple(c): BLOCKED_AT for c in cells}
        for c in map(tuple, cleared):
            r, col = c
            if 0 <= r < self.spec.rows and 0 <= col < self.spec.cols:
                delta[c] = min(0.0, CLEAR_AT - 0.1 - self.logodds[r, col])
        return self._apply(delta, ignore, now)

    def _apply(self, delta: dict[Cell, float], ignore, now: float) -> Change:
        change = Change()
        for cell, d in delta.items():
            r, c = cell
            if not (0 <= r < self.spec.rows and 0 <= c < self.spec.cols) or cell in ignore or self.chart[r, c]:
                continue
            before = self._blocked[r, c]
            self.logodds[r, c] = min(max(self.logodds[r, c] + d, LOGODDS_MIN), LOGODDS_MAX)
            blocked = self.logodds[r, c] >= (CLEAR_AT if before else BLOCKED_AT)
            if blocked != before:
                self._blocked[r, c] = blocked
                (change.blocked if blocked else change.cleared).add(cell)
                self.changes.append((now, cell, bool(blocked)))
                if blocked:
                    self.seen_at[cell] = now
        return change


