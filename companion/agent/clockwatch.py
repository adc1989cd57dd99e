"""Whether the other fish's clocks agree with this fish's: each pose heard is a sample (`companion.clocks`).

A fish whose clock disagrees by more than `companion.clocks.DISAGREE_SHARE`
of the safety margin is logged once (and again when it agrees), planned round
with the margin widened by its offset (`FleetState.set_clock_slack`: what this
fish plans round and checks its plan against), and the plan held against its
latest plan again at once. The majority says which clock is off: this fish's
own offset to the fleet is in every status it publishes (``clock``), with the
fish whose clocks disagree with this one.
"""

from __future__ import annotations

import math

from companion.agent import events as ev
from companion.agent.hazards import Hazards
from companion.agent.memory import FishMemory
from companion.clocks import DISAGREE_SHARE, ClockOffsets, disagrees, own_offset
from companion.fleet import FleetState

SLACK_STEP_S = 0.25  # the widened margin follows the offset in steps of this much, rounded up
# This fish's own offset (the median over the fleet) is weighed this often (monotonic s), not on every
# pose: a fleet of 64 hears 126 poses a second, and the majority moves no faster than its window.
OWN_CHECK_S = 1.0


class ClockWatch:
    """One fish's estimate of the others' clocks and what it does about those that disagree."""

    def __init__(self, mem: FishMemory, fleet: FleetState, hazards: Hazards):
        self.mem, self.fleet, self.hazards = mem, fleet, hazards
        self.offsets = ClockOffsets()
        self.slack: dict[int, float] = {}  # fish -> widened margin (s) for the fish that disagree
        self.own: float | None = None  # this clock's offset to the fleet's
        self.own_off = False
        self._own_at = -math.inf  # monotonic: when the own offset was last weighed

    def on_pose_heard(self, e: ev.PoseHeard) -> list:
        view, pose = e.view, e.pose
        fish = pose["fish"]
        if view.fleet_s is None or fish == self.mem.fish.id:
            return []
        arrival = view.fleet_s - (view.mono_s - e.arrival_mono) * view.clock_rate
        self.offsets.add(fish, float(pose["stamp"]), arrival)
        offset = self.offsets.offset(fish)
        if offset is None:
            return []
        own = []
        if view.mono_s - self._own_at >= OWN_CHECK_S:
            self._own_at = view.mono_s
            own = self._own(view)
        return own + self._peer(view, fish, offset)

    def _peer(self, view: ev.VehicleView, fish: int, offset: float) -> list:
        margin = self.mem.margin_s
        held = self.slack.get(fish, 0.0)
        if disagrees(offset, margin):
            slack = math.ceil(abs(offset) / SLACK_STEP_S) * SLACK_STEP_S
            if slack <= held:
                return []
            if not held:
                self.mem.log.warning("fish %d's clock disagrees with this fish's by %+.1f s: planning round it "
                                     "with the margin widened by %.2f s", fish, offset, slack)
            self.slack[fish] = slack
            self.fleet.set_clock_slack(self.mem.fish.id, fish, slack)
            self._publish_clock()
            other = self.fleet.latest_plan(fish)
            return [] if other is None else self.hazards.on_plan_heard(ev.PlanHeard(view, other))
        if held and abs(offset) < 0.5 * DISAGREE_SHARE * margin:  # agrees again (half the threshold: no flapping)
            self.mem.log.info("fish %d's clock agrees with this fish's again (%+.1f s)", fish, offset)
            del self.slack[fish]
            self.fleet.set_clock_slack(self.mem.fish.id, fish, 0.0)
            self._publish_clock()
        return []

    def _own(self, view: ev.VehicleView) -> list:
        """This clock against the majority's; a status at once when that changes."""
        offsets = self.offsets.offsets()
        own = own_offset(offsets)
        off = own is not None and disagrees(own, self.mem.margin_s)
        if off and not self.own_off:
            self.mem.log.warning("this vehicle's clock is %+.1f s off the fleet's (median of %d fish): check its "
                                 "time source (GPS); the fleet plans round this fish with a wider margin",
                                 own, len(offsets) + 1)
        elif self.own_off and not off:
            self.mem.log.info("this vehicle's clock agrees with the fleet's again (%+.1f s)", own or 0.0)
        changed = off != self.own_off
        self.own_off, self.own = off, own
        self._publish_clock()
        return [self.mem.status(view)] if changed else []

    def _publish_clock(self) -> None:
        """What the next status says (`FishMemory.clock`)."""
        own = self.own
        self.mem.clock = {"offset_s": None if own is None else round(own, 2), "off": self.own_off,
                          "disagree": {str(f): s for f, s in sorted(self.slack.items())}}
