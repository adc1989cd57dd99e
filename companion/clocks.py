"""How far another fish's clock is from this fish's, from the stamps of what it publishes.

Plans are timed on each vehicle's clock (SYSTEM_TIME: GPS time on a real
vehicle), so a vehicle whose clock is off publishes plans that are wrong for
everybody else by that much. Every pose a fish publishes carries its clock's
time at sending; the receiver compares that stamp with its own fleet clock at
arrival. Each sample ``stamp - arrival`` is off the true offset by that
sample's delivery delay and by how far each side's fleet clock, extrapolated
from a SYSTEM_TIME a second old, has drifted (on a lossy, slow link, or while a
clock's rate is still being estimated, each a few tenths of a second either
way): the estimate is the median of the last `WINDOW` samples, and only a full
window is trusted.

Zenoh's sample timestamps are hybrid logical clocks on each process's system
clock, not on the vehicle's: companions on one machine, or on machines synced
by NTP, agree on them whatever a vehicle's clock says, so they cannot show a
vehicle clock that is off; the pose stamps can.

A fish disagrees when its offset is more than `DISAGREE_SHARE` of the safety
margin (`disagrees`): the fleet plans round it with the margin widened by the
offset (`companion.fleet.FleetState.set_clock_slack`) rather than trust its
times. Which clock is off is decided by the majority (`own_offset`): this
fish's offset to the fleet is minus the median of every fish's offset to it,
its own (0) included.
"""

from __future__ import annotations

import statistics
from collections import deque

WINDOW = 10  # samples per fish (5 s of poses at 2 Hz)
MIN_SAMPLES = WINDOW  # before a fish's offset is trusted
# A clock off by more than this share of the safety margin (1 s of the default 3 s) is reported and
# planned round with a widened margin; conflicts are checked at 0.6 of the margin
# (`companion.fleet.CONFLICT_TOLERANCE`), so a smaller offset is inside what the fleet tolerates anyway.
DISAGREE_SHARE = 1 / 3


class ClockOffsets:
    """Each other fish's clock offset to this fish's (theirs minus ours, seconds).

    >>> c = ClockOffsets()
    >>> for k in range(10):
    ...     c.add(2, stamp_s=100.0 + k + 2.0, arrival_s=100.0 + k + (0.5 if k == 3 else 0.0))
    >>> c.offset(2), c.offset(3)
    (2.0, None)
    """

    def __init__(self) -> None:
        self._samples: dict[int, deque[float]] = {}
        # each fish's median, kept as its samples arrive: a fleet of 64 hears 126 poses a second, and
        # every fish reads all the offsets (`offsets`)
        self._offsets: dict[int, float] = {}

    def add(self, fish: int, stamp_s: float, arrival_s: float) -> None:
        """One pose of ``fish``: its stamp (its clock) and when it arrived (this fish's clock)."""
        s = self._samples.setdefault(fish, deque(maxlen=WINDOW))
        s.append(stamp_s - arrival_s)
        if len(s) >= MIN_SAMPLES:
            self._offsets[fish] = statistics.median(s)

    def offset(self, fish: int) -> float | None:
        return self._offsets.get(fish)

    def offsets(self) -> dict[int, float]:
        return dict(self._offsets)

    def forget(self, fish: int) -> None:
        """Start ``fish``'s estimate over (its vehicle restarted, or this one's clock jumped)."""
        self._samples.pop(fish, None)
        self._offsets.pop(fish, None)


def own_offset(offsets: dict[int, float]) -> float | None:
    """This fish's clock offset to the fleet's: minus the median of the others' offsets to it and its own 0;
    None with fewer than two others (two clocks that disagree cannot say which one is off).

    >>> own_offset({1: -2.0, 3: -2.0}), own_offset({2: 2.0, 3: 0.0}), own_offset({1: -2.0})
    (2.0, 0.0, None)
    """
    if len(offsets) < 2:
        return None
    return -statistics.median([0.0, *offsets.values()]) + 0.0


def disagrees(offset_s: float, margin_s: float) -> bool:
    """Whether an offset is more than `DISAGREE_SHARE` of the safety margin.

    >>> disagrees(2.0, 3.0), disagrees(-0.5, 3.0)
    (True, False)
    """
    return abs(offset_s) > DISAGREE_SHARE * margin_s
