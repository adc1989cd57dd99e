"""Bus work gives way to planning: while a fish plans, reading the bus takes at most a share of the time.

A companion's fish plan in their own threads and the bus is read in Zenoh's
callback thread, all under one interpreter lock. A flood of payloads on the
fleet's keys (100,000 hostile ones, a sender gone wrong) would otherwise keep
the lock busy with parsing and stretch every route's planning many times over.
So while any fish plans, once the bus reader has spent `SLICE_S` parsing and
more than `BUS_SHARE` of the time since it last paused (or planning began), it
pauses until its share is back to `BUS_SHARE`. The pause is in Zenoh's
callback: the session takes no samples meanwhile, so a flooding sender is
slowed at the transport (nothing is dropped here). A quiet bus (a 64-fish
fleet's poses and plans take a few per cent of the time) never waits.
"""

from __future__ import annotations

import threading
import time
from contextlib import contextmanager

# Of the time while a fish plans. A flood then slows planning by about 1 / (1 - BUS_SHARE) plus the
# interpreter's own switching; a genuine message waits at most one pause, SLICE_S / BUS_SHARE.
BUS_SHARE = 0.05
SLICE_S = 0.002


class Pacer:
    """Counts the fish planning (`planning`) and paces the bus reader (`charge`)."""

    def __init__(self, share: float = BUS_SHARE, slice_s: float = SLICE_S, clock=time.perf_counter,
                 sleep=time.sleep, work_clock=time.thread_time):
        """``clock`` times the windows; ``work_clock`` the bus work (`reading`)."""
        if not 0.0 < share <= 1.0:
            raise ValueError(f"bus share {share} is not in (0, 1]")
        self.share, self.slice_s = share, slice_s
        self._clock, self._sleep, self._work_clock = clock, sleep, work_clock
        self._lock = threading.Lock()
        self._planners = 0
        self._since: float | None = None  # when the current window began (planning, or the last pause)
        self._used = 0.0  # seconds of bus work in the window
        self.paused_s = 0.0  # in all

    @contextmanager
    def planning(self):
        with self._lock:
            self._planners += 1
        try:
            yield
        finally:
            with self._lock:
                self._planners -= 1

    @contextmanager
    def reading(self):
        """Around one piece of bus work, charged (`charge`) when it is done: the reader thread's own
        processor time, not the wall time, which on a busy interpreter is mostly the wait for its lock."""
        t = self._work_clock()
        yield
        self.charge(self._work_clock() - t)

    def charge(self, seconds: float) -> None:
        """The bus reader spent ``seconds``; pause when it has taken more than its share of a window."""
        now = self._clock()
        if not self._planners:
            self._since, self._used = None, 0.0
            return
        if self._since is None:
            self._since = now - seconds
        self._used += seconds
        pause = self._used / self.share - (now - self._since)
        if self._used >= self.slice_s and pause > 0.0:
            self.paused_s += pause
            self._sleep(pause)
            self._since, self._used = self._clock(), 0.0
