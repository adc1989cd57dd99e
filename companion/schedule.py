"""Where a fish should be when: its mission's waypoints with arrival and departure times, and its lag.

The published plan gives entry times per swept cell, one cell (1.25 s at
0.8 m/s) apart; to keep every fish within a fraction of a second of what the
fleet reserves, the lag is measured on the waypoint polyline instead::

    on the segment from waypoint k (leaves at dep_k) to k + 1 (arrives at arr_k+1),
    at fraction u of it (the fish's projection, clamped to [0, 1]):

        t_expected = dep_k + u * (arr_k+1 - dep_k)
        lag        = now - t_expected          (> 0: late, < 0: early)

At a waypoint with a hold, the fish is on time anywhere in
``[arr_k, dep_k]``, and it is at the waypoint within `HOLD_RADIUS_CELLS` of it:
the vehicle holds where it reached the waypoint's acceptance radius, a little
short of it, not on the segment. The segment pointer only moves forward, so a route that
comes back near itself does not make the fish look minutes early; it moves on to the
nearest leg the fish may be on by now (`LOOKAHEAD_S`), so a fish seen seldom that
turned back past its start unseen does not look later and later.

>>> s = Schedule([((0.5, 0.5), 0.0, 0.0), ((0.5, 4.5), 4.0, 6.0), ((4.5, 4.5), 10.0, 10.0)])
>>> s.lag((0.5, 2.5), now=2.5)   # halfway along the first leg at 2.5 s: half a second late
0.5
>>> s.lag((0.5, 4.5), now=5.0)   # holding at the second waypoint, inside its window
0.0
>>> s.lag((2.5, 4.5), now=7.0)   # halfway down the second leg (due at 8 s): a second early
-1.0
"""

from __future__ import annotations

import math

Point = tuple[float, float]

HOLD_RADIUS_CELLS = 0.5  # a fish this close to a waypoint where it holds is holding there
# The segment pointer may move on to a leg the fish leaves the start of this soon (s) or earlier: a fish
# re-timed whenever it is half a second off is never seconds early, and a leg due later that comes back
# near the fish is not where it is.
LOOKAHEAD_S = 2.0


class Schedule:
    """Waypoints ``(row, col)`` (fractional, cell centres at .5) with arrival and departure times."""

    def __init__(self, stops: list[tuple[Point, float, float]]):
        if not stops:
            raise ValueError("a schedule needs at least one waypoint")
        self.stops = list(stops)
        self.k = 0  # the segment the fish is on: stops[k] -> stops[k + 1]

    def shifted(self, dt: float) -> None:
        """Every time later by ``dt`` seconds (the fish runs ``dt`` late)."""
        self.stops = [(p, arr + dt, dep + dt) for p, arr, dep in self.stops]

    def lag(self, pos: Point, now: float) -> float:
        """How late (s) the fish at ``pos`` is at ``now``; 0 inside a hold window."""
        stops = self.stops
        if len(stops) == 1:
            return _outside(now, stops[0][1], stops[0][2])
        while self.k + 2 < len(stops) and (
                _fraction(pos, stops[self.k][0], stops[self.k + 1][0]) >= 1.0
                or segment_distance(pos, stops[self.k + 1][0], stops[self.k + 2][0])
                < segment_distance(pos, stops[self.k][0], stops[self.k + 1][0])):
            self.k += 1
        self._catch_up(pos, now)
        (a, _, dep_a), (b, arr_b, dep_b) = stops[self.k], stops[self.k + 1]
        u = min(max(_fraction(pos, a, b), 0.0), 1.0)
        if u >= 1.0 or (dep_b > arr_b and math.dist(pos, b) <= HOLD_RADIUS_CELLS):
            return _outside(now, arr_b, dep_b)
        if u <= 0.0:
            return _outside(now, stops[self.k][1], dep_a)
        return now - (dep_a + u * (arr_b - dep_a))

    def _catch_up(self, pos: Point, now: float) -> None:
        """Move the pointer on to the nearest later segment the fish may be on by ``now`` (it leaves its
        start by ``now`` + `LOOKAHEAD_S`), if that is nearer than the current one.

        A fish seen seldom (a busy companion, positions read late) may have turned at a waypoint unseen,
        onto a leg that runs back past the one the pointer is on; the next leg alone is then farther
        than the current one, the pointer stays, and the fish looks later and later: re-timed by that,
        its published plan leaves the cells where it really is to the others.
        """
        stops, d = self.stops, segment_distance(pos, self.stops[self.k][0], self.stops[self.k + 1][0])
        for j in range(self.k + 1, len(stops) - 1):
            if stops[j][2] > now + LOOKAHEAD_S:
                break
            dj = segment_distance(pos, stops[j][0], stops[j + 1][0])
            if dj < d:
                self.k, d = j, dj


def _outside(now: float, lo: float, hi: float) -> float:
    """0 inside [lo, hi], else how far past it (> 0) or before it (< 0)."""
    return now - hi if now > hi else (now - lo if now < lo else 0.0)


def _fraction(p: Point, a: Point, b: Point) -> float:
    """The projection of p on a -> b as a fraction of its length (unclamped; 1 for a zero-length segment)."""
    dr, dc = b[0] - a[0], b[1] - a[1]
    length2 = dr * dr + dc * dc
    if length2 < 1e-12:
        return 1.0
    return ((p[0] - a[0]) * dr + (p[1] - a[1]) * dc) / length2


def segment_distance(p: Point, a: Point, b: Point) -> float:
    """Distance from p to the segment a -> b."""
    u = min(max(_fraction(p, a, b), 0.0), 1.0)
    return math.hypot(p[0] - (a[0] + u * (b[0] - a[0])), p[1] - (a[1] + u * (b[1] - a[1])))
