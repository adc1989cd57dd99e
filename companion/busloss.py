"""What a fish does when its companion cannot hear the fleet, and what the fleet assumes of a fish it cannot hear.

A companion hears the fleet by the samples of the other fish: every fish's
companion publishes its pose about twice a second, whatever its state. So
"not heard for ``[companion] bus_timeout_s``" is the test, the same for a
router that is down, a tether that is cut and a peer partition.

The rules, each with the hazard it prevents:

* **Bus lost** (`bus_lost`): no other fish heard for ``bus_timeout_s`` while
  some were heard before. The fish cannot hear the others' replans and they
  cannot hear its, so when any other fish's last known plan comes within
  `REACH_CELLS` of its own way ahead (`within_reach`, cells only: its times may
  be stale), it stops (POSHOLD) and holds until the bus is back, then replans.
  A companion that never heard another fish cannot tell a lost bus from a fleet
  that is all its own, and keeps going.
* **A fish the others cannot hear** (`silent`): the others keep respecting
  its last plan (it may swim on: nothing came within reach of it) and, for
  good, the cells where it may have stopped (`silent_hold`): its last pose,
  and its plan from there up to where it can have got by the time it stops,
  ``bus_timeout_s`` plus `STOP_ALLOWANCE_S` after it was last heard. Reach is
  symmetric, so a fish that stopped is found in those cells.
"""

from __future__ import annotations

from collections.abc import Iterable

from companion import bus
from companion.grid import GridSpec, cells_near
from companion.track import TRACK_HALFWIDTH_CELLS

# Another fish's last known plan this close (cells, Chebyshev, time not considered) to the way ahead
# of a fish that lost the bus stops it: two cells is the commitment the fleet plans round
# (`companion.fleet.COMMIT_CELLS`).
REACH_CELLS = 2
# Wall seconds a fish that lost the bus may swim on after ``bus_timeout_s``: a tick to notice it and
# the POSHOLD command's round trip, with a lossy link's retry.
STOP_ALLOWANCE_S = 1.5


def bus_lost(heard: dict[int, float], now_mono: float, timeout_s: float) -> bool:
    """Whether none of the other fish (``heard``: fish -> monotonic time last heard) was heard for ``timeout_s``.

    >>> bus_lost({2: 10.0, 3: 11.0}, 14.5, 3.0), bus_lost({2: 10.0, 3: 11.0}, 13.5, 3.0), bus_lost({}, 99.0, 3.0)
    (True, False, False)
    """
    return bool(heard) and now_mono - max(heard.values()) > timeout_s


def silent(heard: dict[int, float], now_mono: float, timeout_s: float) -> set[int]:
    """The fish not heard for ``timeout_s``.

    >>> sorted(silent({2: 10.0, 3: 11.0}, 13.5, 3.0))
    [2]
    """
    return {f for f, t in heard.items() if now_mono - t > timeout_s}


def ahead(plan: bus.Plan, fleet_s: float) -> list[tuple[int, int]]:
    """The cells of a plan its fish has not left by ``fleet_s`` (on the plan's clock): all of a still plan.

    >>> p = bus.Plan("f", 2, 1, 0.0, "planned", (0, 0), (0, 2), ((0, 0), (0, 1), (0, 2)), (0.0, 1.0, 2.0))
    >>> ahead(p, 1.5)
    [(0, 1), (0, 2)]
    """
    if not plan.moving:
        return list(plan.cells)
    times = plan.times
    return [c for k, c in enumerate(plan.cells) if k + 1 >= len(times) or times[k + 1] >= fleet_s]


def within_reach(own: list[tuple[int, int]], others: Iterable[bus.Plan], fleet_s: float,
                 reach_cells: int = REACH_CELLS) -> bus.Plan | None:
    """The first of ``others`` with a cell ahead (`ahead`) within ``reach_cells`` of a cell of ``own``.

    >>> far = bus.Plan("f", 2, 1, 0.0, "reached", (9, 9), (9, 9), ((9, 9),), (0.0,))
    >>> near = bus.Plan("f", 3, 1, 0.0, "planned", (4, 0), (4, 4), ((4, 0), (3, 2)), (0.0, 5.0))
    >>> within_reach([(0, 0), (1, 1)], [far, near], 1.0).fish
    3
    """
    mine = set(own)
    for other in others:
        for r, c in ahead(other, fleet_s):
            if any((r + dr, c + dc) in mine for dr in range(-reach_cells, reach_cells + 1)
                   for dc in range(-reach_cells, reach_cells + 1)):
                return other
    return None


def silent_hold(plan: bus.Plan, since_s: float, at: tuple[float, float] | None, until_s: float,
                spec: GridSpec) -> bus.Plan | None:
    """Where a fish last heard at ``since_s`` (its clock) at point ``at`` (row, col; None: not known) may have
    stopped by ``until_s``: a still plan (status "holding") of the cells round ``at`` and of ``plan``'s
    cells occupied between the two. None for a plan that is not moving (it holds its cells already).

    >>> spec = GridSpec(rows=3, cols=6, cell_m=1.0, origin_lat=33.81, origin_lon=-118.39)
    >>> p = bus.Plan("f", 2, 7, 0.0, "planned", (1, 0), (1, 5), tuple((1, c) for c in range(6)),
    ...              tuple(float(c) for c in range(6)))
    >>> h = silent_hold(p, 1.2, (1.5, 1.5), 3.5, spec)
    >>> h.status, sorted(h.cells), h.times[0]
    ('holding', [(1, 1), (1, 2), (1, 3)], 1.2)
    """
    if not plan.moving:
        return None
    times = plan.times
    held = {c for k, c in enumerate(plan.cells)
            if times[k] <= until_s and (k + 1 >= len(times) or times[k + 1] >= since_s)}
    if at is not None:
        held |= cells_near(at, TRACK_HALFWIDTH_CELLS)
    held = {c for c in held if spec.contains(c)}
    if not held:
        return None
    last = max(held, key=lambda c: next((k for k, p in enumerate(plan.cells) if p == c), -1))
    return bus.still_plan(plan.fleet, plan.fish, plan.seq, since_s, "holding", last, held, plan.goal, spec,
                          plan.replans)


class Heard:
    """When each fish served by another process was last heard on the bus (monotonic s); thread-safe.

    The daemon's dispatcher notes every valid sample; each fish's agent reads a
    copy every tick (`companion.agent.events.BusCheck`). Without a lock: a note
    is one store into a dict of int keys and a copy one call, each of which
    the interpreter makes at once; a lock that 64 fish took every tick kept
    them queuing behind each other.
    """

    def __init__(self) -> None:
        self._at: dict[int, float] = {}

    def note(self, fish: int, mono_s: float) -> None:
        self._at[fish] = mono_s

    def snapshot(self) -> dict[int, float]:
        return dict(self._at)
