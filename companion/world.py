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

Sonar encoding (OBSTACLE_DISTANCE in MAV_FRAME_BODY_FRD; the emulator's
`sitl.sonar` documents the same convention): sector i looks
along ``heading + angle_offset + i * increment`` degrees (clockwise from
north), ``distances`` in cm, ``max_distance + 1`` = nothing within range
(the whole beam is seen free), ``UINT16_MAX`` = sector unused, readings below
``min_distance`` carry no range and are skipped.

The policy for moving obstacles sits next to their model: where they are
predicted (`WorldView.predicted_reservations`, with a berth and their speed
known to 50 %; `WorldView.tight_prediction` without the berth, for when that
seals the way), whether one is coming for the fish (`WorldView.in_the_way`)
and where one crosses the plan ahead (`WorldView.crossing`).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Container
from dataclasses import dataclass, field

import numpy as np

from companion.grid import Cell, GridSpec
from companion.rays import ray_cells, scan_cells

HIT = 0.9
MISS = -0.4
BLOCKED_AT = 1.5
CLEAR_AT = 0.7
GRAZE_CELLS = 0.3  # a beam crossing less of a cell than this tells nothing about it
# the floor bounds how long a cell seen free many times takes to block when something enters it:
# (BLOCKED_AT - LOGODDS_MIN) / HIT = 3 hits, 0.6 s at a 5 Hz sonar
LOGODDS_MIN, LOGODDS_MAX = -1.1, 3.0
UINT16_MAX = 65535
MAX_SECTORS = 72
EXPLAIN_RADIUS_CELLS = 0.3
CHANGE_MEMORY = 512  # blocked/cleared transitions kept for motion estimates
# a cell counts as seen free at this log-odds (two misses): one that becomes blocked soon after
# was entered by something moving, not found as the fish came closer
SEEN_FREE_AT = 2 * MISS
MOVING_WINDOW_S = 6.0  # fleet-clock seconds between seeing a cell free and it blocking that mean "moving in"
MOVING_MEMORY_S = 12.0  # fleet-clock seconds of transitions a motion estimate uses (and it is remembered)
MOTION_EVIDENCE = 2  # cells cleared or moved into, in a group, before it counts as moving (one may be noise)
TRACK_ONSETS = 3  # onsets in a straight run before the way a moving obstacle goes is trusted
PREDICT_HORIZON_S = 15.0  # how far ahead a moving obstacle's track is reserved
UNSURE_HORIZON_S = 4.0  # ... while the way it goes is not known (fewer than TRACK_ONSETS onsets)
# Moving obstacles are planned round with a berth of a cell and their speed known to 50 %; where
# that seals the way, with only the cells they are predicted in and their speed known to this share.
TIGHT_SPEED_ERROR = 0.25
TIGHT_PAD_CELLS = 0.25
# A fish whose cell a moving obstacle is predicted in this soon (fleet s) does not stop for it
# (it would wait to be hit): it replans at once, out of the obstacle's way.
GET_AWAY_S = 6.0
SONAR_MAX_YAW_RATE_DPS = 45.0  # pings taken while turning faster are not mapped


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


class SkippedScan(Exception):
    """A ping that is valid but not to be mapped: taken before the first pose, or while turning too fast."""


def deskew(reading, spec: GridSpec, clock_rate: float) -> tuple[Scan, float, float]:
    """The scan of an ``ObstacleReading`` and where it was taken (north, east m), brought to the ping's time.

    The position came with the last GLOBAL_POSITION_INT before the ping: it is
    moved on by the velocity over the time between them (vehicle seconds,
    ``clock_rate`` of them per local second), and the bearings turned by the
    yaw rate since the last ATTITUDE.

    Raises
    ------
    BadScan
        When its fields make no scan.
    SkippedScan
        When the vehicle has sent no position or heading yet (a sonar pings from
        power-on, before the EKF has an origin: nothing wrong with the ping), or
        it was taken while turning faster than `SONAR_MAX_YAW_RATE_DPS`: the
        beams' bearings are too uncertain.
    """
    pos = reading.position
    if pos is None or reading.heading_deg is None:
        raise SkippedScan("no pose yet")
    scan = Scan.from_reading(reading)
    n, e = spec.latlon_to_ne(pos.lat, pos.lon)
    dt = max(0.0, reading.time_s - pos.time_s) * clock_rate  # vehicle seconds since the fix
    n, e = n + pos.vn_mps * dt, e + pos.ve_mps * dt
    if abs(reading.yaw_rate_dps) > SONAR_MAX_YAW_RATE_DPS:
        raise SkippedScan(f"yaw rate {reading.yaw_rate_dps:.0f} deg/s")
    if reading.heading_time_s is not None:  # bring the heading to the ping's time too
        dt_h = max(0.0, reading.time_s - reading.heading_time_s) * clock_rate
        scan = Scan(tuple(b + reading.yaw_rate_dps * dt_h for b in scan.bearings_deg), scan.ranges_m,
                    scan.max_range_m)
    return scan, n, e


@dataclass
class Change:
    """Cells that became blocked or free with one update."""

    blocked: set[Cell] = field(default_factory=set)
    cleared: set[Cell] = field(default_factory=set)

    def __bool__(self) -> bool:
        return bool(self.blocked or self.cleared)


@dataclass(frozen=True)
class MovingObstacle:
    """A moving obstacle as the sonar saw it: centre (row, col) at fleet time ``t_seen``, velocity in cells/s."""

    rc: tuple[float, float]
    velocity: tuple[float, float]
    t_seen: float
    heading_known: bool


def _latest_run(onsets: list[tuple[float, Cell]]) -> list[tuple[float, Cell]]:
    """The onsets since the obstacle last turned: back from the latest while each step keeps the way of the last."""
    run = onsets[-1:]
    for t, cell in reversed(onsets[:-1]):
        (_, a), (_, b) = run[0], run[min(1, len(run) - 1)]
        step = (a[0] - cell[0], a[1] - cell[1])
        way = (b[0] - a[0], b[1] - a[1]) if len(run) > 1 else step
        if step == (0, 0) or step[0] * way[0] + step[1] * way[1] <= 0:
            break
        run.insert(0, (t, cell))
    return run


def _earliest(s: float, speed: float, error: float) -> float:
    """The earliest time (from now) a body at ``speed`` known to ``error`` is ``s`` cells along its way."""
    return s / (speed * (1 + error)) if s > 0 else s / (speed * (1 - error))


def _latest(s: float, speed: float, error: float) -> float:
    return s / (speed * (1 - error)) if s > 0 else s / (speed * (1 + error))


class WorldView:
    """One fish's belief about the water: the chart plus accumulated sonar evidence."""

    def __init__(self, spec: GridSpec, chart: np.ndarray | None = None):
        if chart is not None and chart.shape != spec.shape:
            raise ValueError(f"chart is {chart.shape[0]} x {chart.shape[1]}, the grid is {spec.rows} x {spec.cols}")
        self.spec = spec
        self.chart = np.zeros(spec.shape, bool) if chart is None else np.asarray(chart, bool).copy()
        self._given_chart = self.chart.copy()  # the chart without the vehicle's fence (`set_fence`)
        self.logodds = np.zeros(spec.shape)
        self._blocked = self.chart.copy()
        self.seen_at: dict[Cell, float] = {}  # uncharted cell -> when it last became blocked
        self.free_at: dict[Cell, float] = {}  # cell -> when beams last saw it free (log-odds <= SEEN_FREE_AT)
        # (t, cell, blocked, appeared): appeared = it became blocked within MOVING_WINDOW_S of being seen free
        self.changes: deque[tuple[float, Cell, bool, bool]] = deque(maxlen=CHANGE_MEMORY)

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

    def blocked_since(self, t: float) -> set[Cell]:
        """The uncharted cells that became blocked after fleet time ``t`` and still are."""
        return {cell for cell, at in self.seen_at.items() if at > t and self._blocked[cell]}

    def moved_in(self, cell: Cell) -> bool:
        """Whether ``cell``'s latest change was becoming blocked soon after beams saw it free (something came in)."""
        return next((appeared for _, c, _, appeared in reversed(self.changes) if c == cell), False)

    def moving_obstacles(self, now: float, window_s: float = MOVING_MEMORY_S) -> list[MovingObstacle]:
        """Obstacles that move, from the blocked/cleared transitions of the last ``window_s``.

        A group of uncharted cells (each within two cells of another) that became
        blocked at different times is one obstacle moving when `MOTION_EVIDENCE`
        of its cells became free again, or became blocked after beams had seen
        them free (`SEEN_FREE_AT`) within `MOVING_WINDOW_S`: something came in.
        A wall found bit by bit as the fish swims past shows neither (a beam
        past a rock's corner, with the pose a little stale, may show one). Its
        position is the centre of the latest onset, at that onset's time. Its
        velocity is the least-squares slope of the onsets of its latest straight
        run (a shuttle that turned back is fitted on the way it goes now); the
        way it goes counts as known (``heading_known``) only from `TRACK_ONSETS`
        onsets on: two may be one cell and its neighbour lit by the same echo.
        """
        recent = [ev for ev in self.changes if now - ev[0] <= window_s]
        groups: list[list[tuple]] = []
        for ev in recent:
            near = [g for g in groups if any(max(abs(ev[1][0] - o[1][0]), abs(ev[1][1] - o[1][1])) <= 2 for o in g)]
            merged = [ev] + [e for g in near for e in g]
            groups = [g for g in groups if g not in near] + [merged]
        out = []
        for g in groups:
            if sum(not blocked or appeared for _, _, blocked, appeared in g) < MOTION_EVIDENCE:
                continue
            run = _latest_run(sorted((t, c) for t, c, blocked, _ in g if blocked))
            if len(run) < 2 or run[-1][0] - run[0][0] < 0.5:
                continue
            ts = np.array([t for t, _ in run])
            rc = np.array([c for _, c in run], float) + 0.5
            v = np.polyfit(ts - ts[-1], rc, 1)[0]
            if 0.05 <= math.hypot(*v) <= 5.0:
                out.append(MovingObstacle((float(rc[-1][0]), float(rc[-1][1])), (float(v[0]), float(v[1])),
                                          float(ts[-1]), len(run) >= TRACK_ONSETS))
        return out

    def predicted_reservations(self, now: float, horizon_s: float = PREDICT_HORIZON_S, berth: int = 1,
                               speed_error: float = 0.5, pad_cells: float = 0.5,
                               unsure: bool = True,
                               obstacles: list[MovingObstacle] | None = None) -> list[tuple[Cell, float, float]]:
        """Where the moving obstacles will be: ``(cell, t_from, t_to)`` for space-time planning.

        Along its straight track, the obstacle's centre is in a cell while its
        distance ``s`` from the latest onset (cells, negative behind it) is between
        the cell's entry and exit; with its speed ``v`` known to ``speed_error``
        (a share), that is from ``t_seen + s_in / (v (1 + e))`` to
        ``t_seen + s_out / (v (1 - e))`` (entry and exit widened by ``pad_cells``),
        so the window widens the farther ahead the cell is. Each cell holds its
        window together with its neighbours within ``berth`` cells, up to
        ``horizon_s`` from now (`UNSURE_HORIZON_S` while its way is not known: a
        way fitted to two onsets may be a cell and its neighbour lit by one
        echo; ``unsure=False`` leaves those out). A turn the obstacle has not
        made yet is not foreseen: the sonar sees it, and the fish replans.
        ``obstacles``: `moving_obstacles` at ``now``, when the caller has them.
        """
        out: dict[Cell, tuple[float, float]] = {}

        def hold(cell: Cell, lo: float, hi: float) -> None:
            for dr in range(-berth, berth + 1):
                for dc in range(-berth, berth + 1):
                    key = (cell[0] + dr, cell[1] + dc)
                    if self.spec.contains(key):
                        a, b = out.get(key, (lo, hi))
                        out[key] = (min(a, lo), max(b, hi))

        for ob in self.moving_obstacles(now) if obstacles is None else obstacles:
            (r, c), (vr, vc) = ob.rc, ob.velocity
            speed = math.hypot(vr, vc)
            if not (ob.heading_known or unsure):
                continue
            ahead_s = horizon_s if ob.heading_known else min(horizon_s, UNSURE_HORIZON_S)
            ur, uc = vr / speed, vc / speed
            behind = 0.5  # the track starts half a cell behind the centre: its own cell is held too
            length = speed * (now + ahead_s - ob.t_seen) * (1 + speed_error) + behind
            cells = list(ray_cells(r - behind * ur, c - behind * uc, math.atan2(uc, -ur), length))
            exits = [s for _, s in cells[1:]] + [length]
            for (cell, s_in), s_out in zip(cells, exits):
                lo = ob.t_seen + _earliest(s_in - behind - pad_cells, speed, speed_error)
                hi = ob.t_seen + _latest(s_out - behind + pad_cells, speed, speed_error)
                if hi < now:
                    continue
                if lo > now + ahead_s or not self.spec.contains(cell):
                    break
                hold(cell, lo, hi)
        return [(cell, lo, hi) for cell, (lo, hi) in out.items()]

    def tight_prediction(self, now: float, unsure: bool = True,
                         obstacles: list[MovingObstacle] | None = None) -> list[tuple[Cell, float, float]]:
        """The cells moving obstacles are predicted in, without a berth (`predicted_reservations`)."""
        return self.predicted_reservations(now, berth=0, speed_error=TIGHT_SPEED_ERROR, pad_cells=TIGHT_PAD_CELLS,
                                           unsure=unsure, obstacles=obstacles)

    def in_the_way(self, now: float, cells: set[Cell]) -> bool:
        """Whether a moving obstacle is predicted in any of ``cells`` (the fish's place) within `GET_AWAY_S`."""
        return any(c in cells and lo <= now + GET_AWAY_S for c, lo, _ in self.tight_prediction(now))

    def crossing(self, now: float, cells, times) -> Cell | None:
        """The first cell of a timed track ahead (after the first, where the fish is) where a moving
        obstacle whose way is known is predicted while the fish is there.

        Only obstacles whose way is known: a way fitted to two onsets may be
        diagonal noise, and replanning round it sends fish on detours into it.
        """
        held: dict[Cell, list[tuple[float, float]]] = {}
        for c, lo, hi in self.tight_prediction(now, unsure=False):
            held.setdefault(c, []).append((lo, hi))
        if not held:
            return None
        for k in range(1, len(cells)):
            t_in, t_out = times[k], times[k + 1] if k + 1 < len(times) else math.inf
            if any(lo <= t_out and hi >= t_in for lo, hi in held.get(tuple(cells[k]), ())):
                return tuple(cells[k])
        return None

    def set_fence(self, fence: np.ndarray) -> Change:
        """Chart the cells the vehicle's geofence blocks, in place of those of the fence charted before.

        A fence is static truth the operator gave, like the chart: its cells are
        blocked whatever the sonar says (and its changes are not motion). A cell
        that a fence no longer holds is free again unless the sonar's evidence
        blocks it.

        >>> w = WorldView(GridSpec(1, 3, 1.0, 0.0, 0.0))
        >>> sorted(w.set_fence(np.array([[True, True, False]])).blocked)
        [(0, 0), (0, 1)]
        >>> ch = w.set_fence(np.array([[False, True, True]]))
        >>> sorted(ch.blocked), sorted(ch.cleared), w.blocked.tolist()
        ([(0, 2)], [(0, 0)], [[False, True, True]])
        """
        if fence.shape != self.spec.shape:
            raise ValueError(f"fence is {fence.shape[0]} x {fence.shape[1]}, the grid is {self.spec.rows} x {self.spec.cols}")
        chart = self._given_chart | fence
        freed = self.chart & ~chart
        before = self._blocked
        self.chart = chart
        self._blocked = chart | np.where(freed, self.logodds >= BLOCKED_AT, before & ~freed)
        rr, cc = np.nonzero(self._blocked != before)
        change = Change()
        for r, c in zip(rr.tolist(), cc.tolist()):
            (change.blocked if self._blocked[r, c] else change.cleared).add((r, c))
        return change

    def sonar_blocked(self) -> set[Cell]:
        """Cells blocked by evidence that the chart does not have."""
        rr, cc = np.nonzero(self._blocked & ~self.chart)
        return set(zip(rr.tolist(), cc.tolist()))

    def integrate(self, scan: Scan, north_m: float, east_m: float, ignore: Container[Cell] = frozenset(),
                  now: float = 0.0) -> Change:
        """Add one scan taken at (north, east); ``ignore`` holds cells to leave alone (other fish).
        The cell the fish is in is never marked: its own beams start there."""
        row, col = self.spec.ne_to_rc(north_m, east_m)
        cell_m = self.spec.cell_m
        lengths = [(scan.max_range_m if rng is None else rng) / cell_m for rng in scan.ranges_m]
        rs, cs, hit = scan_cells(row, col, np.array([math.radians(b) for b in scan.bearings_deg], float),
                                 np.array(lengths, float), np.array([rng is not None for rng in scan.ranges_m], bool),
                                 self.chart, GRAZE_CELLS, EXPLAIN_RADIUS_CELLS)
        delta = {(r, c): HIT if h else MISS for r, c, h in zip(rs.tolist(), cs.tolist(), hit.tolist())}
        return self._apply(delta, ignore, now)

    def add_reported(self, cells, ignore: set[Cell] = frozenset(), now: float = 0.0, cleared=()) -> Change:
        """Merge another fish's report: its new obstacle cells count as a confirmed hit each, and
        the cells it saw clear again drop below the threshold here too (the newest sighting wins)."""
        delta = {tuple(c): BLOCKED_AT for c in cells}
        for c in map(tuple, cleared):
            r, col = c
            if 0 <= r < self.spec.rows and 0 <= col < self.spec.cols:
                delta[c] = min(0.0, CLEAR_AT - 0.1 - self.logodds[r, col])
        return self._apply(delta, ignore, now)

    def water_at(self, cell: Cell, now: float = 0.0) -> Change:
        """A fish of the fleet is in ``cell``: it is water, whatever echoes said. A fish's echo taken
        before its first pose was heard (so not left out as a fish) would otherwise block the cell,
        maybe another fish's goal, until beams happen to cross it again."""
        r, c = cell
        if not (0 <= r < self.spec.rows and 0 <= c < self.spec.cols) or not self._blocked[r, c]:
            return Change()
        return self._apply({cell: min(0.0, CLEAR_AT - 0.1 - self.logodds[r, c])}, (), now)

    def _apply(self, delta: dict[Cell, float], ignore, now: float) -> Change:
        """Add each cell's log-odds change (on the grid, not charted, not in ``ignore``), in order."""
        change = Change()
        rows, cols = self.spec.shape
        cells = [cell for cell in delta if 0 <= cell[0] < rows and 0 <= cell[1] < cols and cell not in ignore]
        if not cells:
            return change
        # whole arrays: a ping tells of dozens of cells, and 64 fish's sonars ping five times a second
        rs, cs = np.array(cells).T
        d = np.array([delta[c] for c in cells])
        mine = ~self.chart[rs, cs]
        rs, cs, d = rs[mine], cs[mine], d[mine]
        cells = [c for c, m in zip(cells, mine.tolist()) if m]
        before = self._blocked[rs, cs]
        odds = np.minimum(np.maximum(self.logodds[rs, cs] + d, LOGODDS_MIN), LOGODDS_MAX)
        self.logodds[rs, cs] = odds
        for i in np.flatnonzero((d < 0) & (odds <= SEEN_FREE_AT)).tolist():
            self.free_at[cells[i]] = now
        blocked = odds >= np.where(before, CLEAR_AT, BLOCKED_AT)
        for i in np.flatnonzero(blocked != before).tolist():
            cell, now_blocked = cells[i], bool(blocked[i])
            self._blocked[cell] = now_blocked
            (change.blocked if now_blocked else change.cleared).add(cell)
            appeared = now_blocked and now - self.free_at.get(cell, -math.inf) <= MOVING_WINDOW_S
            self.changes.append((now, cell, now_blocked, appeared))
            if now_blocked:
                self.seen_at[cell] = now
        return change
