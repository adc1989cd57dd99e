"""What the other fish have planned: reservations, conflicts, and who yields.

A plan's ``cells``/``times`` (fleet clock) say that the fish occupies
``cells[k]`` from ``times[k]`` to ``times[k+1]``; the last cell (its goal, or
where it holds) from its time on, for good. Widened by the safety margin m,
each becomes a reservation ``(cell, times[k] - m, times[k+1] + m)``. A
plan's committed part (`committed`) ends at its ``until`` instead. A plan
that is not moving (no_path, holding, reached) holds every one of its cells
for good: the cells round the point where its fish stopped, which can be
anywhere in its cell (to a reader that holds only the last cell for good, as
SPEC section 6 reads, the others are held for an instant: nothing is lost).

Conflicts (SPEC section 6): two fish in the same cell at overlapping
(widened) times, or two fish swapping adjacent cells in the same interval.

Start in priority order: a fish plans its first route once every fish that
outranks it has published one (prioritised planning, as in Silver's
cooperative A*), so the fleet's first plans need no replans among themselves.

Fleet rule: a fish plans around the plans of every fish with a higher
priority (lower number first, ties by lower id) and around every fish that
is not moving (holding, no path, reached, or a lost fish's last plan until it
is released), and round the committed part of every other fish's plan: the
cells it enters in the next seconds, which it cannot get out of sooner
than it can replan and turn, whatever its priority (a fish that replans for
a rock must not route through the cell a lower-priority fish is crossing). A
fish whose current plan conflicts with a plan it respects that arrives later
replans. Priorities form a strict order, so the fish with
the highest priority never yields and every replan is caused by a plan higher
up: the fleet settles after at most one round per priority level.
"""

from __future__ import annotations

import bisect
import math
import threading
import time
from dataclasses import dataclass

from companion.grid import Cell
from companion.planner import Reservations

MOVING = "planned"


@dataclass(frozen=True)
class Conflict:
    kind: str  # "vertex" or "swap"
    cell: Cell
    t: float
    other: int

    def __str__(self) -> str:
        return f"{self.kind} conflict with fish {self.other} at {list(self.cell)} t={self.t:.1f}"


def occupancy(plan: dict, margin_s: float) -> list[tuple[Cell, float, float]]:
    """The widened occupancy intervals of a plan (see module docstring)."""
    cells, times = plan["cells"], plan["times"]
    still = plan.get("status", MOVING) != MOVING
    out = []
    for k, cell in enumerate(cells):
        t_in = times[k]
        t_out = math.inf if still else times[k + 1] if k + 1 < len(cells) else plan.get("until", math.inf)
        out.append(((int(cell[0]), int(cell[1])), t_in - margin_s, t_out + margin_s))
    return out


def committed(plan: dict, until: float) -> dict:
    """The part of a moving plan its fish is bound to by ``until`` (fleet clock): the cells it enters
    by then, the last one held until the plan leaves it (key ``until``), not for good.

    >>> p = {"fish": 2, "cells": [[0, 0], [0, 1], [0, 2]], "times": [10.0, 11.0, 12.0]}
    >>> committed(p, 11.5)["cells"], committed(p, 11.5)["until"]
    ([[0, 0], [0, 1]], 12.0)
    >>> committed(p, 20.0) is p
    True
    """
    times = plan["times"]
    n = max(bisect.bisect_right(times, until), 1)
    if n >= len(times):
        return plan
    return {**plan, "cells": plan["cells"][:n], "times": times[:n], "until": times[n]}


def reservations_for(plans, t0: float, sec_per_cell: float, margin_s: float, wait_s: float = 1.0) -> Reservations:
    """The `Reservations` a fish plans around, from the plans it must respect."""
    intervals = []
    for plan in plans:
        intervals.extend(occupancy(plan, margin_s))
    return Reservations(tuple(intervals), t0=t0, sec_per_cell=sec_per_cell, wait_s=wait_s)


def first_conflict(mine: dict, other: dict, margin_s: float) -> Conflict | None:
    """The earliest conflict between two timed plans, or None."""
    occ = {}
    for cell, lo, hi in occupancy(other, margin_s):
        occ.setdefault(cell, []).append((lo, hi))
    found: list[Conflict] = []
    for cell, lo, hi in occupancy(mine, 0.0):
        for olo, ohi in occ.get(cell, ()):
            if lo <= ohi and olo <= hi:
                found.append(Conflict("vertex", cell, max(lo, olo), other["fish"]))
                break
    found.extend(_swaps(mine, other))
    return min(found, key=lambda c: c.t) if found else None


def _swaps(a: dict, b: dict) -> list[Conflict]:
    """a moves c1 -> c2 while b moves c2 -> c1 over overlapping step intervals."""
    if a.get("status", MOVING) != MOVING or b.get("status", MOVING) != MOVING:
        return []  # a fish that is not moving swaps with nobody
    steps_b = {}
    for k in range(len(b["cells"]) - 1):
        steps_b.setdefault((tuple(b["cells"][k]), tuple(b["cells"][k + 1])), []).append(
            (b["times"][k], b["times"][k + 1]))
    out = []
    for k in range(len(a["cells"]) - 1):
        c1, c2 = tuple(a["cells"][k]), tuple(a["cells"][k + 1])
        if c1 == c2:
            continue
        for lo, hi in steps_b.get((c2, c1), ()):
            if a["times"][k] <= hi and lo <= a["times"][k + 1]:
                out.append(Conflict("swap", c1, max(a["times"][k], lo), b["fish"]))
    return out


def outranks(a_priority: int, a_id: int, b_priority: int, b_id: int) -> bool:
    """Whether fish a has the higher priority (lower number first, then lower id)."""
    return (a_priority, a_id) < (b_priority, b_id)


@dataclass
class Peer:
    """What this process knows of one fish (local or remote)."""

    fish: int
    priority: int
    plan: dict | None = None
    pose: dict | None = None
    alive: bool = True
    lost_since: float | None = None


class FleetState:
    """The latest plan, pose and liveliness of every fish, shared by the local agents (thread-safe)."""

    def __init__(self, priorities: dict[int, int], release_after_s: float):
        self._lock = threading.Lock()
        self._priorities = dict(priorities)
        self.release_after_s = release_after_s
        self.peers: dict[int, Peer] = {}
        self.stale = 0

    def priority(self, fish: int) -> int:
        return self._priorities.get(fish, fish)

    def _peer(self, fish: int) -> Peer:
        if fish not in self.peers:
            self.peers[fish] = Peer(fish, self.priority(fish))
        return self.peers[fish]

    def update_plan(self, plan: dict) -> bool:
        """Keep a plan if it is newer than the one held; False (and counted) for a stale seq."""
        with self._lock:
            peer = self._peer(plan["fish"])
            if peer.plan is not None and plan["seq"] <= peer.plan["seq"]:
                if plan["seq"] < peer.plan["seq"]:
                    self.stale += 1
                return False
            peer.plan = plan
            return True

    def waiting_for(self, fish: int, live_only: bool = False) -> list[int]:
        """The fleet's fish that outrank ``fish`` and have published no plan yet (in priority order);
        ``live_only``: only those heard from (a pose or a plan) and not gone from the bus."""
        with self._lock:
            ahead = [f for f in self._priorities
                     if outranks(self.priority(f), f, self.priority(fish), fish)
                     and (f not in self.peers or self.peers[f].plan is None)
                     and (not live_only or (f in self.peers and self.peers[f].alive))]
        return sorted(ahead, key=lambda f: (self.priority(f), f))

    def latest_plan(self, fish: int) -> dict | None:
        with self._lock:
            peer = self.peers.get(fish)
            return None if peer is None else peer.plan

    def update_pose(self, pose: dict) -> None:
        with self._lock:
            self._peer(pose["fish"]).pose = pose

    def set_alive(self, fish: int, alive: bool, now: float | None = None) -> None:
        with self._lock:
            peer = self._peer(fish)
            peer.alive = alive
            peer.lost_since = None if alive else (now if now is not None else time.monotonic())

    def plans_to_respect(self, fish: int, now_mono: float | None = None,
                         commit_until: float | None = None) -> list[dict]:
        """What fish must plan around (`respected`) of every other fish's latest plan."""
        return [r for r in (self.respected(fish, p, now_mono, commit_until) for p in self.latest_plans(fish))
                if r is not None]

    def latest_plans(self, exclude: int) -> list[dict]:
        """The latest plan of every fish but ``exclude``."""
        with self._lock:
            return [p.plan for p in self.peers.values() if p.fish != exclude and p.plan is not None]

    def respects_all(self, fish: int, plan: dict) -> bool:
        """Whether fish must keep clear of all of another fish's plan: that fish outranks it or is not moving."""
        other = plan["fish"]
        return plan["status"] != MOVING or outranks(self.priority(other), other, self.priority(fish), fish)

    def respected(self, fish: int, plan: dict, now_mono: float | None = None,
                  commit_until: float | None = None) -> dict | None:
        """What of another fish's plan fish must plan around: all of it when that fish outranks it or
        is not moving; else its part committed by ``commit_until`` (fleet clock; None: nothing).
        Nothing of a lost fish's plan once it is released."""
        now_mono = time.monotonic() if now_mono is None else now_mono
        other = plan["fish"]
        if other == fish or not plan["cells"]:
            return None
        with self._lock:
            peer = self._peer(other)
            if peer.lost_since is not None and now_mono - peer.lost_since > self.release_after_s:
                return None  # released: its last plan no longer holds its cells
        if self.respects_all(fish, plan):
            return plan
        return None if commit_until is None else committed(plan, commit_until)

    def positions(self, exclude: int) -> list[Cell]:
        """Last known cells of the other fish (their sonar echoes are not obstacles)."""
        with self._lock:
            return [(p.pose["row"], p.pose["col"]) for p in self.peers.values()
                    if p.fish != exclude and p.pose is not None]
