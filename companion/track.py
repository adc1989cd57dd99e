"""What a fish sweeps along its mission, and when: the timed track the fleet keeps clear.

A fish swims the straight segments between its waypoints, not the grid path
the planner found, so the cells the fleet must keep clear are the cells a band
`TRACK_HALFWIDTH_CELLS` either side of each segment touches. A fish tracks its
line to about 0.15 cells, so another fish outside the band's cells is at least
half a cell away.

The track starts where the fish really sets off: it swims on while a plan is
made and uploaded, up to a cell from its start cell's centre, and then heads
straight for the next waypoint from there (`stops`).

>>> first = last = {(0, 0): 10.0, (0, 2): 12.5}
>>> timed_track(stops([(0, 0), (0, 2)], first, last))
([(0, 0), (0, 1), (0, 2)], [10.0, 11.25, 12.5])
"""

from __future__ import annotations

import math

from companion.grid import Cell, Point, band_cells, cell_of, centre
from companion.schedule import segment_distance

Stop = tuple[Point, float, float]  # a point the fish swims through (row, col), its arrival and departure

# Published tracks cover a band this wide either side of each segment: a fish tracks its line to
# about 0.15 cells, so another fish outside the band's cells is at least half a cell away.
TRACK_HALFWIDTH_CELLS = 0.35


def waypoint_times(cells: list[Cell], times: list[float], waypoints: list[Cell], t0: float,
                   sec_per_cell: float) -> tuple[dict[Cell, float], dict[Cell, float]]:
    """When the fish arrives at and leaves each waypoint (fleet clock; they differ by a planned wait).

    From the planner's timed ``cells``/``times`` where it planned in time, else
    at ``sec_per_cell`` along the waypoints from ``t0``.

    >>> waypoint_times([], [], [(0, 0), (0, 3)], 100.0, 2.0)
    ({(0, 0): 100.0, (0, 3): 106.0}, {(0, 0): 100.0, (0, 3): 106.0})
    """
    if times:
        first = {c: times[i] for i, c in reversed(list(enumerate(cells)))}
        last = {c: times[i] for i, c in enumerate(cells)}
        return first, last
    first, last, t = {}, {}, t0
    for i, c in enumerate(waypoints):
        if i:
            t += math.dist(waypoints[i - 1], c) * sec_per_cell
        first[c] = last[c] = t
    return first, last


def stops(waypoints: list[Cell], first: dict[Cell, float], last: dict[Cell, float],
          origin: Point | None = None, via_start: bool = False) -> list[Stop]:
    """The points the fish swims through, with arrival and departure times (fleet clock).

    The waypoints' centres (``first``/``last``: `waypoint_times`); with
    ``origin``, from where the fish really is: straight on to the second
    waypoint, or back through the first one's centre when its mission has a
    waypoint there (``via_start``).
    """
    out = [(centre(c), first[c], last[c]) for c in waypoints]
    if origin is None:
        return out
    t = first[waypoints[0]]
    return [(origin, t, t)] + (out if via_start or len(out) == 1 else out[1:])


def along_route(waypoints: list[Cell], p: Point, upto: int | None = None) -> int:
    """The index of the waypoint a fish at ``p`` swims to (at least 1): the end of the segment
    between waypoint centres nearest to it (the first of equally near ones), of those that end at
    ``upto`` at the latest.

    >>> along_route([(0, 0), (0, 4), (4, 4)], (1.5, 4.5)), along_route([(0, 0), (0, 4), (4, 4)], (1.5, 4.5), 1)
    (2, 1)
    """
    best, nearest = 1, math.inf
    for i in range(1, len(waypoints) if upto is None else min(upto + 1, len(waypoints))):
        d = segment_distance(p, centre(waypoints[i - 1]), centre(waypoints[i]))
        if d < nearest - 1e-9:
            best, nearest = i, d
    return best


def timed_track(route: list[Stop]) -> tuple[list[Cell], list[float]]:
    """The cells the fish sweeps along its stops, and when it enters each (fleet clock).

    Every cell the band `TRACK_HALFWIDTH_CELLS` either side of each segment
    touches, entered when the fish's projection on the segment reaches the
    cell centre's (at least when the cell before it was entered), leaving at
    each stop's departure time (waits included).
    """
    cells, times = [cell_of(route[0][0])], [route[0][1]]
    for (a, _, ta), (b, tb, _) in zip(route, route[1:]):
        dr, dc = b[0] - a[0], b[1] - a[1]
        length2 = dr * dr + dc * dc or 1.0

        def along(c: Cell, a=a, dr=dr, dc=dc, length2=length2) -> float:
            return min(max(((c[0] + 0.5 - a[0]) * dr + (c[1] + 0.5 - a[1]) * dc) / length2, 0.0), 1.0)

        for c in sorted(band_cells(a, b, TRACK_HALFWIDTH_CELLS) - {cell_of(a)}, key=along):
            if c != cells[-1]:
                cells.append(c)
                times.append(max(times[-1], ta + along(c) * (tb - ta)))
    return cells, times


def hold_times(cells: list[Cell], times: list[float], waypoints: list[Cell]) -> list[float]:
    """Seconds to wait at each waypoint: the planned waits in its cell (0 without reservations).

    >>> hold_times([(0, 0), (0, 0), (0, 1)], [0.0, 2.0, 3.0], [(0, 0), (0, 1)])
    [2.0, 0.0]
    """
    if not times:
        return [0.0] * len(waypoints)
    waits: dict[Cell, float] = {}
    for k in range(len(cells) - 1):
        if cells[k] == cells[k + 1]:
            waits[cells[k]] = waits.get(cells[k], 0.0) + times[k + 1] - times[k]
    return [waits.pop(w, 0.0) for w in waypoints]


def nearest_index(cell: Cell, cells) -> int:
    """The index of the track cell nearest ``cell`` (Manhattan): where on its track the fish is."""
    return min(range(len(cells)), key=lambda i: abs(cells[i][0] - cell[0]) + abs(cells[i][1] - cell[1]))


def distance_to_track(p: Point, track: list[Cell]) -> float:
    """Distance (cells) from a fractional (row, col) point to the nearest swept cell centre."""
    if not track:
        return 0.0
    return min(math.hypot(p[0] - (r + 0.5), p[1] - (c + 0.5)) for r, c in track)
