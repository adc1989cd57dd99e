"""The fleet clock: the vehicle's UNIX time (SYSTEM_TIME), extrapolated on the local monotonic clock."""

from __future__ import annotations

import collections
import logging

log = logging.getLogger(__name__)


class FleetClock:
    """The vehicle's UNIX time (SYSTEM_TIME) extrapolated on the local monotonic clock.

    The emulator's clock runs at ``--speedup`` times the wall clock, so a plain
    offset would be wrong by (speedup - 1) seconds per second since the last
    sample. The rate is estimated over the samples of the last `WINDOW_S`
    seconds (oldest to newest, so receive jitter averages out); it is 1 until
    the samples span `MIN_SPAN_S`. A clock that runs backwards restarts the estimate.

    >>> c = FleetClock()
    >>> c.now(5.0) is None
    True
    >>> for m in range(4):
    ...     c.update(unix_s=1000.0 + 10 * m, mono_s=float(m))
    >>> c.rate, c.now(3.5)
    (10.0, 1035.0)
    """

    WINDOW_S = 30.0
    MIN_SPAN_S = 0.5  # four SYSTEM_TIME samples at a speedup of 8 (1 Hz on the vehicle's clock)

    def __init__(self) -> None:
        self._samples: collections.deque[tuple[float, float]] = collections.deque(maxlen=1000)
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

    def now(self, mono_s: float) -> float | None:
        """Fleet time (UNIX seconds on the vehicle's clock) at local monotonic ``mono_s``; None before any sample."""
        if not self._samples:
            return None
        u1, m1 = self._samples[-1]
        return u1 + self.rate * (mono_s - m1)
