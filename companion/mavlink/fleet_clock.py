"""The fleet clock: the vehicle's UNIX time (SYSTEM_TIME), extrapolated on the local monotonic clock."""

from __future__ import annotations

import collections
import logging

log = logging.getLogger(__name__)


class FleetClock:
    """The vehicle's UNIX time (SYSTEM_TIME) extrapolated on the local monotonic clock.

    The emulator's clock runs at ``--speedup`` times the wall clock, so a plain
    offset would be wrong by (speedup - 1) seconds per second since the last
    sample. Each sample is timed when the link's reader took it, which on a
    busy interpreter (64 fish on 2 cores) is up to a second or two after it
    arrived, and never before: a sample read late makes a clock run from it
    read behind by as much, and every plan timed on it with it. So the clock
    runs from the sample read soonest of the last `LEAD_S` (the one that puts
    the vehicle's time latest, as NTP trusts its least delayed exchange). The
    rate, first from the oldest and newest samples of the last `WINDOW_S`, is
    then taken between the samples read soonest of the first and of the last
    `LEAD_S` of them; it is 1 until the samples span `MIN_SPAN_S`. A clock that
    runs backwards restarts the estimate.

    >>> c = FleetClock()
    >>> c.now(5.0) is None
    True
    >>> for m in range(10):  # 10 vehicle seconds a second; the last sample read half a second late
    ...     c.update(unix_s=1000.0 + 10 * m, mono_s=m + (0.5 if m == 9 else 0.0))
    >>> c.rate, c.now(9.5)
    (10.0, 1095.0)
    """

    WINDOW_S = 30.0
    MIN_SPAN_S = 0.5  # four SYSTEM_TIME samples at a speedup of 8 (1 Hz on the vehicle's clock)
    LEAD_S = 5.0  # longer than the interpreter's stalls under load; short enough for a rate off by 1 % to add 0.05 s

    def __init__(self) -> None:
        self._samples: collections.deque[tuple[float, float]] = collections.deque(maxlen=1000)
        self._lead: tuple[float, float] | None = None  # (unix_s, mono_s) of the sample the clock runs from
        self.rate = 1.0

    def update(self, unix_s: float, mono_s: float) -> None:
        """Add one SYSTEM_TIME sample: the vehicle's UNIX time and the local monotonic time of receipt."""
        if self._samples and unix_s < self._samples[-1][0]:
            log.info("vehicle clock went back by %.3f s; restarting the fleet clock", self._samples[-1][0] - unix_s)
            self._samples.clear()
            self.rate = 1.0
        self._samples.append((unix_s, mono_s))
        while mono_s - self._samples[0][1] > self.WINDOW_S:
            self._samples.popleft()
        (u0, m0), (u1, m1) = self._samples[0], self._samples[-1]
        if m1 - m0 >= self.MIN_SPAN_S:
            self.rate = (u1 - u0) / (m1 - m0)
            (u0, m0) = self._soonest(s for s in self._samples if s[1] - m0 <= self.LEAD_S)
            (u1, m1) = self._soonest(s for s in self._samples if mono_s - s[1] <= self.LEAD_S)
            if m1 - m0 >= self.MIN_SPAN_S:
                self.rate = (u1 - u0) / (m1 - m0)
        self._lead = self._soonest(s for s in self._samples if mono_s - s[1] <= self.LEAD_S)

    def _soonest(self, samples) -> tuple[float, float]:
        """Of ``samples``, the one read soonest after it was sent: the latest vehicle time at the current rate."""
        return max(samples, key=lambda s: s[0] - self.rate * s[1])

    def now(self, mono_s: float) -> float | None:
        """Fleet time (UNIX seconds on the vehicle's clock) at local monotonic ``mono_s``; None before any sample."""
        if self._lead is None or not self._samples:
            return None
        u, m = self._lead
        return u + self.rate * (mono_s - m)
