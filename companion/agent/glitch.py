"""Position glitches: a reported position that jumps farther than the fish can swim is not believed at once.

A GPS or EKF glitch makes the position jump metres for a second and come
back. Believed, it would replan the fish from where it is not ("off path"),
fill the map with obstacles seen from the wrong place, and replan it again
when the position comes back. So a position farther from the last one
believed than the fish can have swum since (`plausible`) is ignored: no
progress or off-path check, no sonar, no replan, no pose published, until the
position is plausible again. A jump that stays becomes plausible as time
passes (the allowance grows with the time since the last position believed),
so a real change (an EKF reset, a vehicle moved by hand) is taken after a few
seconds: at most one replan for it.
"""

from __future__ import annotations

import math

from companion.grid import GridSpec

# A reported position may move this much farther than the fish can swim (noise, a late message).
JUMP_SLACK_M = 1.0
# ... and this much faster than its cruise speed (currents, a speed set on the vehicle).
SPEED_FACTOR = 1.5


def plausible(jump_m: float, dt_s: float, speed_mps: float) -> bool:
    """Whether a fish at ``speed_mps`` can have moved ``jump_m`` in ``dt_s`` (vehicle seconds).

    >>> plausible(0.5, 0.25, 0.8), plausible(5.0, 0.25, 0.8), plausible(5.0, 4.0, 0.8)
    (True, False, True)
    """
    return jump_m <= JUMP_SLACK_M + SPEED_FACTOR * speed_mps * max(dt_s, 0.0)


class PositionCheck:
    """The last position believed, and whether the latest one is (`update`)."""

    def __init__(self, spec: GridSpec, speed_mps: float, log):
        self.spec, self.speed_mps, self.log = spec, speed_mps, log
        self.trusted: tuple[float, float, float] | None = None  # north m, east m, monotonic s
        self.suspect_since: float | None = None  # monotonic s

    @property
    def suspect(self) -> bool:
        return self.suspect_since is not None

    def update(self, position, mono_s: float, clock_rate: float) -> bool:
        """Take the link's latest position (``GlobalPosition``, ``time_s`` monotonic); whether it is believed."""
        n, e = self.spec.latlon_to_ne(position.lat, position.lon)
        if self.believes(position, clock_rate):
            if self.suspect:
                self.log.info("position believed again after %.1f s (the jump was ignored)", mono_s - self.suspect_since)
                self.suspect_since = None
            self.trusted = (n, e, position.time_s)
            return True
        if not self.suspect:
            tn, te, _ = self.trusted
            self.log.warning("position jumped %.1f m: ignoring it (a GPS or EKF glitch?) until it is plausible again",
                             math.hypot(n - tn, e - te))
            self.suspect_since = mono_s
        return False

    def believes(self, position, clock_rate: float) -> bool:
        """Whether a position (``GlobalPosition``) is plausible from the last one believed."""
        if self.trusted is None:
            return True
        n, e = self.spec.latlon_to_ne(position.lat, position.lon)
        tn, te, tt = self.trusted
        return plausible(math.hypot(n - tn, e - te), abs(position.time_s - tt) * clock_rate, self.speed_mps)
