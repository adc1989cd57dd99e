"""When a fish replans: debounce, urgency and the rate limit.

Triggers come in bursts (a wall found ping by ping, a cascade of plans), so
the first trigger sets the time (`request`, after the debounce) and later ones
within the window join it. Each trigger says from when (fleet clock) it may
no longer be deferred by the rate limit: ``-inf`` for an obstacle (at once), a
conflict's time less `IMMINENT_CONFLICT_S` for a conflict, ``inf`` for what
can always wait. The most urgent trigger of those joined brings its urgency and
its reason, so an obstacle is never stuck behind a deferred conflict.

A request is about the route the fish swims (a conflict, an obstacle near it,
being off it) unless it says ``any_route`` (the bus or the link back, a new
fence, the first plan): when a new route sets off, the requests made about the
one it replaces while it was planned are moot (`forget_route`); the new route is
checked afresh.

The rate limit counts replans over the last minute (monotonic clock): a
replan that is not urgent waits a second while ``max_per_min`` are reached; an
urgent one only beyond `URGENT_REPLAN_FACTOR` times that (a loop).

>>> s = ReplanScheduler(debounce_s=0.2, max_per_min=10)
>>> s.request("vertex conflict", now=100.0, urgent_at=500.0)
>>> s.request("obstacle at [3, 4] near the path", now=100.05, urgent_at=-math.inf)
>>> s.due, s.reason, s.urgent_at
(100.2, 'obstacle at [3, 4] near the path', -inf)
"""

from __future__ import annotations

import math
from collections import deque

IMMINENT_CONFLICT_S = 20.0  # fleet seconds: a conflict closer than this is replanned whatever the rate
URGENT_REPLAN_FACTOR = 2  # even urgent replans wait beyond this many times max_replans_per_min (a loop)
RATE_WINDOW_S = 60.0
DEFER_S = 1.0  # a replan the rate limit holds back is tried again this much later


class ReplanScheduler:
    """One fish's pending replan: when it is due, why, and from when it is urgent."""

    def __init__(self, debounce_s: float, max_per_min: int):
        self.debounce_s = debounce_s
        self.max_per_min = max_per_min
        self.due: float | None = None  # monotonic
        self.reason = ""
        self.urgent_at = math.inf  # fleet clock
        self.any_route = False  # a request that holds whatever the route joined (`forget_route`)
        self.taken_any_route = False  # the same, of the replan last taken (`admit` defers it with it)
        self.recent: deque[float] = deque()  # monotonic times of the replans let through

    def request(self, reason: str, now: float, urgent_at: float = math.inf, delay_s: float | None = None,
                any_route: bool = False) -> None:
        """Ask for a replan ``delay_s`` after ``now`` (the debounce by default; none for "start");
        ``any_route``: whatever route the fish swims (`forget_route` keeps it)."""
        if delay_s is None:
            delay_s = 0.0 if reason == "start" else self.debounce_s
        due = now + delay_s
        self.any_route = self.any_route or any_route
        if self.due is None:
            self.due, self.reason, self.urgent_at = due, reason, urgent_at
            return
        self.due = min(self.due, due)
        if urgent_at < self.urgent_at:
            self.reason, self.urgent_at = reason, urgent_at

    def request_for_conflict(self, reason: str, conflict_t: float, now: float) -> None:
        """A conflict with a plan the fish respects: urgent `IMMINENT_CONFLICT_S` before it happens."""
        self.request(reason, now, urgent_at=conflict_t - IMMINENT_CONFLICT_S)

    def take(self, now: float, fleet_now: float) -> tuple[str, bool] | None:
        """The replan due at ``now`` (reason, urgent), removed from the schedule; None when none is due."""
        if self.due is None or now < self.due:
            return None
        self.due, self.taken_any_route, self.any_route = None, self.any_route, False
        return self.reason, fleet_now >= self.urgent_at

    def forget_route(self) -> None:
        """A new route set off: drop the pending replan unless a request about any route joined it.

        >>> s = ReplanScheduler(debounce_s=0.2, max_per_min=10)
        >>> s.request("vertex conflict", now=100.0)
        >>> s.forget_route(); s.due is None
        True
        >>> s.request("vertex conflict", now=100.0); s.request("bus back", now=100.1, any_route=True)
        >>> s.forget_route(); s.due
        100.2
        """
        if self.due is not None and not self.any_route:
            self.due, self.reason, self.urgent_at = None, "", math.inf

    def admit(self, reason: str, urgent: bool, now: float) -> bool:
        """Whether the rate limit lets a replan through at ``now`` (counted); if not, it is asked again
        `DEFER_S` later with its urgency."""
        while self.recent and now - self.recent[0] > RATE_WINDOW_S:
            self.recent.popleft()
        limit = URGENT_REPLAN_FACTOR * self.max_per_min if urgent else self.max_per_min
        if len(self.recent) >= limit:
            self.request(reason, now + DEFER_S, urgent_at=self.urgent_at, any_route=self.taken_any_route)
            return False
        self.recent.append(now)
        return True
