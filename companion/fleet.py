"""What the other fish have planned, and the fleet rules: reservations, conflicts, who yields to whom.

What a plan occupies, widened by the safety margin, and when two plans conflict
is `companion.conflict`: the reservations another fish plans round
(`reservations_for`) and the conflicts a published plan is checked for. A
plan's committed part (`committed`) ends at its ``until``.

The rules, each with the hazard it prevents:

* **Start in priority order**: a fish plans its first route once every fish
  that outranks it has published one (prioritised planning, as in Silver's
  cooperative A*), so the fleet's first plans need no replans among
  themselves (`FleetState.waiting_for`); except a fish that another fish's
  plan comes through soon while it waits: nobody plans round a fish with no
  plan, so it plans at once, round the plans there are, and gets out of the
  way (`companion.agent.core.JUMP_QUEUE_S`).
* **Priority**: a fish plans round all of the plans of every fish with a
  higher priority (lower number first, ties by lower id) and of every fish
  that is not moving (holding, no path, reached, or a lost fish's last plan
  until it is released). Priorities form a strict order, so the first fish
  never yields and every replan is caused by a plan higher up: the fleet
  settles after at most one round per priority level (`FleetState.respected`).
* **Commitment**: every fish plans round what every other fish, whatever its
  priority, will swim before it can change course (the ``react_s`` its plan
  publishes: its debounce, then a stop or a replan, upload and start, as long
  as its own took last), counted from when the new plan is out (its own
  debounce, planning, upload and start, as long as they took last), and
  `COMMIT_CELLS` cells of travel after that: a fish
  that replans for a rock must not route through the cell a lower-priority
  fish is crossing, nor one it enters before it hears the new plan and turns
  (`committed`, `commit_until`).
* **Who gives way in a race** (`binding`): a lower-priority fish's committed
  cells bind a fish only when that fish planned round the fish's current plan
  and still runs into it (it cannot get out of the way); two fish that
  replanned at the same moment must not both give way again.
* **Tolerance**: plans are made with the full safety margin but a published
  plan is replanned only when another comes closer than `CONFLICT_TOLERANCE`
  of it (`check_margin`), so a fish re-timed by a second does not start a
  fleet-wide cascade of replans.
"""

from __future__ import annotations

import bisect
import collections
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np


from companion.bus import Plan
from companion.conflict import Conflict, first_conflict, occupancy, sliced
from companion.grid import Cell
from companion.planner import Reservations

# Every fish plans round this many cells of travel of every other fish beyond its reaction time,
# whatever their priorities: a fish cannot get out of the way sooner than it can react and turn.
COMMIT_CELLS = 2.0
# A published plan is replanned only when another comes closer than this share of the safety
# margin: a fish that sets off 0.2 s late, or a neighbour re-timed by a second, must not start a
# fleet-wide cascade of replans (which then hits the rate limit and defers the replans that matter).
CONFLICT_TOLERANCE = 0.6
# The cells within this many of another fish's last known cell are its own echoes, not obstacles: a
# remote fish's pose is up to half a second old. A ping read late (in a busy process, up to seconds
# after it was taken, when the fish it saw has swum on) leaves out those round the fish's cells of the
# last `TRAIL_S` (monotonic s) too; the cells a fish has just swum through are water anyway, but a rock
# next to them would be missed while a fish passes, so a ping read at once does not.
AROUND_CELLS = 2
TRAIL_S = 2.0


def committed(plan: Plan, until: float) -> Plan:
    """The part of a moving plan its fish is bound to by ``until`` (fleet clock): the cells it enters
    by then, the last one held until the plan leaves it (``until``), not for good.

    >>> p = Plan("f", 2, 1, 10.0, "planned", (0, 0), (0, 2), ((0, 0), (0, 1), (0, 2)), (10.0, 11.0, 12.0))
    >>> committed(p, 11.5).cells, committed(p, 11.5).until
    (((0, 0), (0, 1)), 12.0)
    >>> committed(p, 20.0) is p
    True
    """
    times = plan.times
    n = max(bisect.bisect_right(times, until), 1)
    if n >= len(times):
        return plan
    return sliced(plan, 0, n, until=times[n])


def commit_until(now: float, sec_per_cell: float) -> float:
    """Until when (fleet clock) another fish's plan binds a fish travelling ``sec_per_cell``."""
    return now + COMMIT_CELLS * sec_per_cell


def check_margin(safety_margin_s: float) -> float:
    """The margin a published plan must keep to the plans it respects before it is replanned."""
    return safety_margin_s * CONFLICT_TOLERANCE


def reservations_for(plans: Iterable[Plan], t0: float, sec_per_cell: float, margin_s: float,
                     wait_s: float = 1.0) -> Reservations:
    """The `Reservations` a fish plans around, from the plans it must respect."""
    return Reservations.join((occupancy(plan, margin_s) for plan in plans),
                             t0=t0, sec_per_cell=sec_per_cell, wait_s=wait_s)


def outranks(a_priority: int, a_id: int, b_priority: int, b_id: int) -> bool:
    """Whether fish a has the higher priority (lower number first, then lower id)."""
    return (a_priority, a_id) < (b_priority, b_id)


class Cover:
    """For each cell of the grid (from (0, 0); it grows as farther cells come), how many trail cells are
    within `AROUND_CELLS` of it (`Around`).

    A count grid changed one window at a time (`add`, one array operation under a lock of its own)
    and read without a lock (`get`): every fish's pose moves it, from 64 threads, and with the counts
    in a dict updated cell by cell under the fleet's lock, 20 to 40 of them at a time waited for
    that lock, and each tick took a second.

    >>> cover = Cover(); cover.add((0, 1), +1); cover.add((4, 4), +1); cover.add((4, 4), -1)
    >>> cover.get((2, 3), 0), cover.get((3, 4), 0), cover.get((-1, 0), 0), cover.get((90, 0), 0)
    (1, 0, 0, 0)
    """

    def __init__(self):
        self._lock = threading.Lock()
        self.grid = np.zeros((0, 0), np.int32)

    def add(self, cell: Cell, step: int) -> None:
        """Count the cells round ``cell`` once more (+1) or once less (-1)."""
        n = AROUND_CELLS
        r1, c1 = cell[0] + n + 1, cell[1] + n + 1
        if r1 <= 0 or c1 <= 0:
            return  # all of it off the grid
        with self._lock:
            grid = self.grid
            if r1 > grid.shape[0] or c1 > grid.shape[1]:
                grid = np.zeros((max(r1, grid.shape[0]), max(c1, grid.shape[1])), np.int32)
                grid[:self.grid.shape[0], :self.grid.shape[1]] = self.grid
                self.grid = grid
            grid[max(cell[0] - n, 0):r1, max(cell[1] - n, 0):c1] += step

    def get(self, cell: Cell, default: int = 0) -> int:
        grid, (r, c) = self.grid, cell
        return int(grid[r, c]) if 0 <= r < grid.shape[0] and 0 <= c < grid.shape[1] else default


class Around:
    """The cells within `AROUND_CELLS` of the trail of any fish but one (a container, read without the lock).

    ``cover`` counts, for each cell, the trail cells (or the last cells) within
    `AROUND_CELLS` of it; the asking fish's own count round its ``trail`` (or
    its last cell) is taken off. Kept as poses arrive (`FleetState.update_pose`):
    each fish's sonar asks on every ping, and building the set anew took
    63 x 25 cells each time with 64 fish.

    >>> a = Around({(0, 0): 1, (0, 3): 2}, trail=[(0, 1)])
    >>> (0, 0) in a, (0, 3) in a, (5, 5) in a
    (False, True, False)
    """

    __slots__ = ("cover", "trail")

    def __init__(self, cover: Cover | dict[Cell, int], trail: list[Cell]):
        self.cover, self.trail = cover, trail

    def __contains__(self, cell: Cell) -> bool:
        n = self.cover.get(cell, 0)
        r, c = cell
        for tr, tc in self.trail:
            if n and abs(r - tr) <= AROUND_CELLS and abs(c - tc) <= AROUND_CELLS:
                n -= 1
        return n > 0


class Poses:
    """Every fish's latest position and velocity, one row per fish: lat, lon (degrees), velocity north and
    east (m/s), and the fleet time it was taken (`companion.agent.guard` checks a fish against all the
    others at once). Rows are written whole under a lock of its own and read as a copy without it.

    >>> poses = Poses(); poses.put(3, 33.8, -118.4, 0.5, 0.0, 10.0)
    >>> ids, rows = poses.table(); ids.tolist(), rows[0].tolist()
    ([3], [33.8, -118.4, 0.5, 0.0, 10.0])
    """

    def __init__(self):
        self._lock = threading.Lock()
        self._slot: dict[int, int] = {}
        self._table = (np.zeros(0, np.int64), np.zeros((0, 5)))  # replaced whole when it grows

    def put(self, fish: int, lat: float, lon: float, vn_mps: float, ve_mps: float, stamp: float) -> None:
        with self._lock:
            i = self._slot.get(fish)
            if i is None:
                ids, rows = self._table
                i = self._slot[fish] = len(ids)
                self._table = (np.append(ids, fish), np.vstack([rows, np.full((1, 5), np.nan)]))
            self._table[1][i] = (lat, lon, vn_mps, ve_mps, stamp)

    def table(self) -> tuple[np.ndarray, np.ndarray]:
        """(fish ids, rows): a copy, as it was at one instant."""
        ids, rows = self._table
        return ids, rows.copy()


@dataclass
class Peer:
    """What this process knows of one fish (local or remote)."""

    fish: int
    priority: int
    plan: Plan | None = None
    pose: dict | None = None
    alive: bool = True
    lost_since: float | None = None
    held: Plan | None = None  # where it may have stopped while it is not heard (`companion.busloss.silent_hold`)
    trail: collections.deque = field(default_factory=collections.deque)  # (entered, cell), oldest first
    lock: threading.Lock = field(default_factory=threading.Lock, repr=False, compare=False)  # its writers'


class FleetState:
    """The latest plan, pose and liveliness of every fish, shared by the local agents (thread-safe).

    Readers take no lock. Every agent reads the fleet on every plan it hears
    and every tick, and with 64 fish in one process the readers queued on the
    lock behind each other (a sixth of a profiled 64-fish run was spent
    waiting there). Each read is one reference read of a `Peer` attribute, or
    a copy of ``peers``' values, which the interpreter does atomically; a
    `Peer` is created under the fleet's lock and never removed, and a write
    replaces a whole plan or pose, never part of one. Writers of one fish's
    plan and trail take that fish's lock (`Peer.lock`): each fish is written
    by one thread, its own or the bus's, and one lock for all of them kept
    dozens of threads waiting.
    """

    def __init__(self, priorities: dict[int, int], release_after_s: float):
        self._lock = threading.Lock()
        self._priorities = dict(priorities)
        self.release_after_s = release_after_s
        self.peers: dict[int, Peer] = {}
        self.stale = 0
        self._slack: dict[tuple[int, int], float] = {}  # (fish, other) -> seconds other's clock disagrees with fish's
        self._cover = Cover()  # `Around`, round the trails
        self._cover_now = Cover()  # `Around`, round the last cells
        self.poses = Poses()

    def priority(self, fish: int) -> int:
        return self._priorities.get(fish, fish)

    def _peer(self, fish: int) -> Peer:
        """The fish's `Peer`, created if new (call with the lock held)."""
        if fish not in self.peers:
            self.peers[fish] = Peer(fish, self.priority(fish))
        return self.peers[fish]

    def _writing(self, fish: int) -> Peer:
        """The fish's `Peer`, created under the fleet's lock only if new."""
        peer = self.peers.get(fish)
        if peer is None:
            with self._lock:
                peer = self._peer(fish)
        return peer

    def _all(self) -> list[Peer]:
        """A snapshot of the peers, taken without the lock."""
        return list(self.peers.values())

    def update_plan(self, plan: Plan) -> bool:
        """Keep a plan if it is newer than the one held; False (and counted) for a stale seq."""
        peer = self._writing(plan.fish)
        with peer.lock:
            held = peer.plan
            if held is None or plan.seq > held.seq:
                peer.plan = plan
                return True
        if plan.seq < held.seq:
            with self._lock:  # one count for the fleet, from every fish's thread
                self.stale += 1
        return False

    def waiting_for(self, fish: int, live_only: bool = False) -> list[int]:
        """The fleet's fish that outrank ``fish`` and have published no plan yet (in priority order);
        ``live_only``: only those heard from (a pose or a plan) and not gone from the bus."""
        peers = dict(self.peers)
        ahead = [f for f in self._priorities
                 if outranks(self.priority(f), f, self.priority(fish), fish)
                 and (f not in peers or peers[f].plan is None)
                 and (not live_only or (f in peers and peers[f].alive))]
        return sorted(ahead, key=lambda f: (self.priority(f), f))

    def latest_plan(self, fish: int) -> Plan | None:
        peer = self.peers.get(fish)
        return None if peer is None else peer.plan

    def latest_pose(self, fish: int) -> dict | None:
        peer = self.peers.get(fish)
        return None if peer is None else peer.pose

    def update_pose(self, pose: dict, now: float | None = None, located: bool = True) -> None:
        """The fish's latest pose; ``now`` (monotonic, default the clock's) moves its trail (`Around`).
        ``located``: into `poses` too; not for a fish of this process, whose link puts it there at every
        position it reads (this pose, taken at a tick, is older than its stamp says)."""
        peer = self._writing(pose["fish"])
        peer.pose = pose
        if located:
            # a pose without a velocity (a companion that does not send one) is taken as standing still,
            # one without a time is not used
            self.poses.put(pose["fish"], pose["lat"], pose["lon"], pose.get("vn") or 0.0, pose.get("ve") or 0.0,
                           pose.get("stamp", np.nan))
        self._follow(peer, (pose["row"], pose["col"]), now if now is not None else time.monotonic())

    def _follow(self, peer: Peer, cell: Cell, now: float) -> None:
        """Move the fish's trail on to ``cell`` at ``now``; its cells left more than `TRAIL_S` ago drop off."""
        trail = peer.trail
        if trail and trail[-1][1] == cell and (len(trail) < 2 or trail[1][0] >= now - TRAIL_S):
            return  # nothing to do, without a lock (every local fish, every tick)
        with peer.lock:
            if not trail or trail[-1][1] != cell:
                if trail:
                    self._cover_now.add(trail[-1][1], -1)
                trail.append((now, cell))
                self._cover.add(cell, +1)
                self._cover_now.add(cell, +1)
            while len(trail) > 1 and trail[1][0] < now - TRAIL_S:
                self._cover.add(trail.popleft()[1], -1)

    def set_alive(self, fish: int, alive: bool, now: float | None = None) -> None:
        with self._lock:
            peer = self._peer(fish)
            peer.alive = alive
            peer.lost_since = None if alive else (now if now is not None else time.monotonic())

    def set_held(self, fish: int, held: Plan | None) -> None:
        """The cells a fish that is not heard may have stopped in (None: it is heard again); respected
        like its plan."""
        with self._lock:
            self._peer(fish).held = held

    def set_clock_slack(self, fish: int, other: int, slack_s: float) -> None:
        """Widen the margin ``fish`` keeps to ``other``'s plans by ``slack_s`` (0: their clocks agree)."""
        with self._lock:
            self._slack[(fish, other)] = slack_s

    def plans_to_respect(self, fish: int, now_mono: float | None = None,
                         commit_until: float | None = None) -> list[Plan]:
        """What fish must plan around (`respected`) of every other fish's latest plan."""
        return [r for r in (self.respected(fish, p, now_mono, commit_until) for p in self.latest_plans(fish))
                if r is not None]

    def latest_plans(self, exclude: int) -> list[Plan]:
        """The latest plan of every fish but ``exclude``, and where a fish that is not heard may hold."""
        return [plan for p in self._all() if p.fish != exclude for plan in (p.plan, p.held) if plan is not None]

    def respects_all(self, fish: int, plan: Plan) -> bool:
        """Whether fish must keep clear of all of another fish's plan: that fish outranks it or is not moving."""
        other = plan.fish
        return not plan.moving or outranks(self.priority(other), other, self.priority(fish), fish)

    def respected(self, fish: int, plan: Plan, now_mono: float | None = None,
                  commit_until: float | None = None) -> Plan | None:
        """What of another fish's plan fish must plan around: all of it when that fish outranks it or
        is not moving; else its part committed by ``commit_until`` (fleet clock; None: nothing) plus
        the time that fish needs to react (``react_s``).
        Nothing of a lost fish's plan once it is released."""
        now_mono = time.monotonic() if now_mono is None else now_mono
        if plan.fish == fish or not plan.cells:
            return None
        peer = self.peers.get(plan.fish)
        if peer is not None and peer.lost_since is not None and now_mono - peer.lost_since > self.release_after_s:
            return None  # released: its last plan no longer holds its cells
        slack = self._slack.get((fish, plan.fish), 0.0)
        if slack:
            plan = sliced(plan, 0, slack_s=slack)
        if self.respects_all(fish, plan):
            return plan
        return None if commit_until is None else committed(plan, commit_until + plan.react_s)

    def around_others(self, fish: int, late: bool = False) -> Around:
        """The cells round the other fish's last cells, or (``late``: for a ping read late) round their
        trails: their sonar echoes are not obstacles (`TRAIL_S`)."""
        peer = self.peers.get(fish)
        trail = list(peer.trail) if peer is not None else []
        if not late:
            return Around(self._cover_now, [c for _, c in trail[-1:]])
        return Around(self._cover, [c for _, c in trail])

    # ---- the rules between one fish's plan and the others' -----------------

    def binding(self, fish: int, own: Plan | None, other: Plan, until: float,
                now_mono: float | None = None) -> Plan | None:
        """What of another fish's plan fish's published plan ``own`` must keep clear of.

        `respected` with the commitment ``until``, except the committed cells of
        a lower-priority fish that planned without ``own`` (its
        ``planned_round`` has another seq of this fish): that fish replans round
        ``own`` when it hears it, and two fish that replanned at once must not
        both give way again. One that planned round it and still runs into it
        cannot get out of the way in time.
        """
        bound = self.respected(fish, other, now_mono, commit_until=until)
        if bound is None or self.respects_all(fish, other):
            return bound
        known = other.planned_round
        if known is not None and (own is None or known.get(str(fish)) != own.seq):
            return None
        return bound

    def may_open_the_way(self, fish: int, other: Plan) -> bool:
        """Whether a new plan of a fish that ``fish`` plans round (it outranks it) moves on or arrives:
        a holding fish's way may be open now (another holder's no_path opens nothing, so two
        holders do not wake each other in turn)."""
        return other.status in ("planned", "reached") and outranks(
            self.priority(other.fish), other.fish, self.priority(fish), fish)

    def first_binding_conflict(self, fish: int, own: Plan, until: float, margin_s: float,
                               now_mono: float | None = None) -> Conflict | None:
        """The first conflict of ``own`` with what binds it (`binding`) among the latest plans, in the
        order they are held; None when it keeps clear of them all."""
        for plan in self.latest_plans(exclude=fish):
            other = self.binding(fish, own, plan, until, now_mono)
            c = None if other is None else first_conflict(own, other, margin_s)
            if c is not None:
                return c
        return None
