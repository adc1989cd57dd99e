"""The last line between two fish: a fish about to come too close to another stops, whatever the plans say.

The plans keep the fish apart while each hears the others' in time. On a
companion serving 64 fish on two cores that does not always hold: two fish
that replan at the same moment each set off round the other's plan before, and
one hears the other's new plan too late to stop short of it; a fish that swims
out of a cell it shares with another (it may: it cannot get out otherwise)
passes within half a cell of it. So ten times a second the companion's guard
thread (`companion.agent.executor.guard_round`; not the fish's own thread, which
may wait seconds for a mission start or its turn on a loaded interpreter)
predicts, for every vehicle that swims, its closest approach to every
fish near it from where both are and how they swim, straight on (the other's
pose moved on from when it was taken), over the time its stop takes,
`GUARD_MARGIN_S` more and, on the guard thread, the time since its last round
(the horizon H):

    d(t)  = d0 + w t            d0: from this fish to the other, w = v_other - v_own
    t*    = clamp(-(d0 . w) / |w|^2, 0, H)
    d_min = |d(t*)|

A vehicle that reaches its mission's next waypoint within H turns there: from
then on, for the rest of H, it is checked swimming the next leg at its cruise
speed, against the others moved on to that moment (`Guard.next_leg`); a route
that turns at a waypoint next to a fish standing still would otherwise be seen
heading for that fish only once it had turned, too late to stop short of it.

When d_min < `GUARD_CELLS` and they close (d0 . w < 0), the vehicle is asked
for POSHOLD at once, and the fish's core then stops it (`Guard.on_tripped`),
publishes its hold and replans round the other; a fish moving away, or
standing still, does not stop. Two fish closer than half a cell touch. Before a
new route sets off, its first leg is checked the same way with the fish
swimming it at its cruise speed, and the next leg too when the first only goes
back to the start cell's centre (`Guard.hold_start`), and routes are planned
off the cells right next to a fish standing still (`Guard.keep_off`).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from companion.agent import events as ev
from companion.agent.memory import FishMemory, FishState
from companion.fleet import FleetState
from companion.grid import Cell, Point

# A predicted closest approach below this many cells stops the fish (two fish closer than half a cell
# touch; the fish track their lines to about 0.15 cells each).
GUARD_CELLS = 0.75
GUARD_RANGE_CELLS = 4.0  # only fish this close are checked (two at 0.8 m/s close 4 cells in 2.5 s)
# The horizon is the time the fish's stop takes (`FishMemory.stop_s`) and this much more (fleet s):
# the tick, how old the poses are, braking.
GUARD_MARGIN_S = 1.0
MOVING_MPS = 0.1  # slower than this a fish counts as standing still: stopping it changes nothing
POSE_MAX_AGE_S = 3.0  # an older pose says nothing of where the fish is now (fleet s)
GUARD_WAIT_S = 1.0  # a route held back at its start is planned again this much later (monotonic s)
# A route keeps off the cells whose centre lies this close (cells) to a fish standing still nearby: its
# hold covers the cells within 0.35 cells of it, and a route through the centre of the next cell, where
# it stands near the edge, passes closer than `GUARD_CELLS` and the fish's tracking error (0.15 cells).
KEEP_OFF_CELLS = GUARD_CELLS + 0.15


def closing(own: np.ndarray, here: np.ndarray, v: np.ndarray, horizon_s: np.ndarray,
            ids: np.ndarray, there: np.ndarray, w: np.ndarray,
            after_s: np.ndarray | None = None) -> list[tuple[int, float, float] | None]:
    """For each of n fish (ids ``own``, at ``here``, velocity ``v``: n x 2, cells and cells/s; horizons
    ``horizon_s``) the nearest approach under `GUARD_CELLS` to the m fish (``ids``, ``there``, ``w``)
    within `GUARD_RANGE_CELLS` that it closes on, as (that fish, d_min in cells, t* in fleet s), or
    None: every fish of a companion at once. ``after_s``: each of the n is where ``here`` says that
    many fleet seconds from now (a leg after a turn), the others moved on by as much, and t* counts
    from now.

    >>> ids, there = np.array([1, 2]), np.array([[0.0, 0.0], [0.0, 3.0]])
    >>> closing(ids, there, np.array([[0.0, 1.0], [0.0, -1.0]]), np.array([1.0, 2.0]), ids, there,
    ...         np.array([[0.0, 1.0], [0.0, -1.0]]))  # head-on: they meet in 1.5 s
    [None, (1, 0.0, 1.5)]
    """
    after_s = np.zeros(len(own)) if after_s is None else after_s.astype(float)
    k, d, t = _closing(own.astype(np.int64), here.astype(float), v.astype(float), horizon_s.astype(float), after_s,
                       ids.astype(np.int64), there.astype(float), w.astype(float), GUARD_RANGE_CELLS, GUARD_CELLS)
    return [(int(ids[k[i]]), float(d[i]), float(after_s[i] + t[i])) if k[i] >= 0 else None for i in range(len(own))]


@njit(cache=True)
def _closing(own, here, v, horizon_s, after_s, ids, there, w, range_cells, guard_cells):
    """`closing`'s pairs, compiled: an array computation of numpy's let the interpreter go at every
    step on 64 x 64 pairs, and the guard thread queued for it again behind a companion's 200 threads
    each time (a round took up to half a second). This keeps it, as the kernel runs in microseconds."""
    n, m = own.shape[0], ids.shape[0]
    best_k, best_d, best_t = np.full(n, -1, np.int64), np.full(n, np.inf), np.zeros(n)
    for i in range(n):
        for j in range(m):
            d0r = there[j, 0] + w[j, 0] * after_s[i] - here[i, 0]
            d0c = there[j, 1] + w[j, 1] * after_s[i] - here[i, 1]
            wr, wc = w[j, 0] - v[i, 0], w[j, 1] - v[i, 1]
            dw = d0r * wr + d0c * wc
            if ids[j] == own[i] or dw >= 0.0 or d0r * d0r + d0c * d0c >= range_cells * range_cells:
                continue  # itself, not closing, or too far to matter
            t = min(max(-dw / max(wr * wr + wc * wc, 1e-12), 0.0), horizon_s[i])
            d = math.hypot(d0r + wr * t, d0c + wc * t)
            if d < guard_cells and d < best_d[i]:
                best_k[i], best_d[i], best_t[i] = j, d, t
    return best_k, best_d, best_t


def warm_up() -> None:
    """Compile the guard's kernel, or load it from numba's cache, now rather than at the first check."""
    one = np.zeros((1, 2))
    _closing(np.zeros(1, np.int64), one, one, np.zeros(1), np.zeros(1), np.ones(1, np.int64), one, one, 1.0, 1.0)


def moving(view: ev.VehicleView) -> bool:
    """Whether the vehicle swims (`MOVING_MPS`)."""
    p = view.state.position
    return p is not None and math.hypot(p.vn_mps, p.ve_mps) >= MOVING_MPS


class Guard:
    """One fish's check of its closest approach to the fish round it (see the module docstring)."""

    def __init__(self, mem: FishMemory, fleet: FleetState):
        self.mem, self.fleet = mem, fleet
        spec = mem.spec
        # the grid's lat/lon -> (row, col) is linear (`GridSpec.latlon_to_ne`): its two slopes, once
        n0, e0 = spec.latlon_to_ne(spec.origin_lat, spec.origin_lon)
        n1, e1 = spec.latlon_to_ne(spec.origin_lat + 1.0, spec.origin_lon + 1.0)
        self._per_deg = np.array([-(n1 - n0), e1 - e0]) / spec.cell_m
        self._origin = np.array([spec.origin_lat, spec.origin_lon])
        self.stops = 0  # how often the guard stopped this fish

    def under_way(self, view: ev.VehicleView) -> tuple[Point, np.ndarray, float] | None:
        """Where the fish is, its velocity (cells/s) and its horizon (fleet s) when the guard watches it:
        its vehicle swims, whatever the fish's state or the vehicle's last HEARTBEAT say (a vehicle sets
        off as soon as the mission start reaches it, the acknowledgements may take seconds more, and its
        mode is heard once a second). Reads and changes nothing: the companion's guard thread asks it
        for every fish ten times a second (`companion.agent.executor.guard_round`), whatever the fish's
        own thread is waiting for."""
        st = view.state
        if view.fleet_s is None or not moving(view):
            return None
        v = np.array([-st.position.vn_mps, st.position.ve_mps]) / self.mem.spec.cell_m  # rows count southwards
        return self.mem.position(view), v, self.horizon_s(view)

    def tripped(self, view: ev.VehicleView) -> str | None:
        """Why the fish must stop now, under way (a fish it is about to come within `GUARD_CELLS` of), or None."""
        motion = self.under_way(view)
        if motion is None:
            return None
        found = self._closing(view, *motion)
        leg = None if found is not None else self.next_leg(view, *motion)
        if leg is not None:
            found = self._closing(view, leg[1], leg[2], motion[2] - leg[0], leg[0])
        return None if found is None else why_tripped(found)

    def next_leg(self, view: ev.VehicleView, here: Point, v: np.ndarray,
                 horizon_s: float) -> tuple[float, Point, np.ndarray] | None:
        """The leg after the mission item the vehicle swims to, when it gets there within ``horizon_s``:
        (fleet s until then, the item's place, the velocity on the next leg at its cruise speed in
        cells/s), or None (no next leg, not swimming towards the item, not there in time)."""
        route, current = self.mem.route, view.state.mission_current
        if route is None or current is None or not 1 <= current < len(route.items) - 1:
            return None
        item, after = np.array(route.items[current]), np.array(route.items[current + 1])
        to_item, way, speed = item - np.array(here), after - item, math.hypot(*v)
        if speed == 0.0 or to_item @ v <= 0.0 or not way.any():
            return None
        t = math.hypot(*to_item) / speed
        if t >= horizon_s:
            return None
        return t, (float(item[0]), float(item[1])), way / math.hypot(*way) / self.mem.sec_per_cell

    def on_tripped(self, e: ev.GuardTripped) -> list:
        """Stop (confirmed, and the hold published, `Voyage.on_stopped`) and replan from where it stands;
        the vehicle was asked for POSHOLD already, when the guard thread found it."""
        if self.mem.state != FishState.RUNNING or self.mem.stopped:
            return []
        self.stops += 1
        self.mem.replan.request(e.why, e.view.mono_s, urgent_at=-math.inf, delay_s=0.0)
        return [ev.Stop(e.why, 0.0)]

    def hold_start(self, view: ev.VehicleView, legs: list[Point]) -> list | None:
        """None when a route whose first legs head from where the fish is to each point of ``legs`` may set
        off; else what holds it back: on one of them it would come within `GUARD_CELLS` of a fish (the
        plans keep clear of the cells round that fish, not of where in them it is), so it is planned again
        `GUARD_WAIT_S` later (the other may be on its way out meanwhile), and the fish stops: in AUTO, a
        vehicle sets off on a new mission as soon as it has it (ArduSub restarts the run at item 1)."""
        if view.fleet_s is None or view.state.position is None:
            return None
        here = self.mem.position(view)
        for toward in legs:
            way = np.array(toward) - np.array(here)
            found = self._closing(view, here, way / np.hypot(*way) / self.mem.sec_per_cell,
                                  self.horizon_s(view)) if way.any() else None
            if found is not None:
                break
        else:
            return None
        why = f"not set off: its first leg comes within {found[1]:.2f} cells of fish {found[0]}"
        self.mem.replan.request(why, view.mono_s + GUARD_WAIT_S, urgent_at=-math.inf, delay_s=0.0)
        return [] if self.mem.stopped else [ev.Stop(why, 0.0)]

    def keep_off(self, view: ev.VehicleView) -> frozenset[Cell]:
        """The cells (`KEEP_OFF_CELLS`) round the fish within `GUARD_RANGE_CELLS` that stand still, but the
        one this fish is in: a route planned through them would be stopped by the guard."""
        if view.fleet_s is None or view.state.position is None:
            return frozenset()
        ids, there, w = self.others(view)
        here = np.array(self.mem.position(view))
        still = (ids != self.mem.fish.id) & (np.hypot(*w.T) * self.mem.spec.cell_m < MOVING_MPS) & (
            np.hypot(*(there - here).T) < GUARD_RANGE_CELLS)
        cells = {(r, c) for p in there[still] for r in range(int(p[0]) - 1, int(p[0]) + 2)
                 for c in range(int(p[1]) - 1, int(p[1]) + 2) if math.hypot(r + 0.5 - p[0], c + 0.5 - p[1]) < KEEP_OFF_CELLS}
        return frozenset(cells - {self.mem.cell(view)})

    def horizon_s(self, view: ev.VehicleView) -> float:
        """Fleet seconds ahead the closest approach is looked for: as long as a stop takes, and more."""
        return self.mem.stop_s() * view.clock_rate + GUARD_MARGIN_S

    def others(self, view: ev.VehicleView, now: float | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The fish whose poses are recent (`POSE_MAX_AGE_S`), this one too: ids, where they are at ``now``
        (fleet s; default the view's: row, col, their pose moved on at their velocity from when it was
        taken), and that velocity (cells/s)."""
        ids, rows = self.fleet.poses.table()
        age = (view.fleet_s if now is None else now) - rows[:, 4]
        keep = np.abs(age) <= POSE_MAX_AGE_S
        rows, age = rows[keep], age[keep]
        w = rows[:, 2:4] * np.array([-1.0, 1.0]) / self.mem.spec.cell_m  # rows count southwards
        return ids[keep], (rows[:, 0:2] - self._origin) * self._per_deg + w * np.clip(age, 0.0, None)[:, None], w

    def _closing(self, view: ev.VehicleView, here: Point, v: np.ndarray, horizon_s: float, after_s: float = 0.0):
        """`closing` for this fish at ``here`` swimming at ``v`` (cells/s), ``after_s`` from now."""
        ids, there, w = self.others(view)
        return closing(np.array([self.mem.fish.id]), np.array([here]), v[None, :], np.array([horizon_s]), ids, there,
                       w, np.array([after_s]))[0]


def why_tripped(found: tuple[int, float, float]) -> str:
    return f"fish {found[0]} {found[1]:.2f} cells off in {found[2]:.1f} s"
