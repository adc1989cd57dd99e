"""Whether this fish's companion hears the fleet, and what the fish does when it does not (`companion.busloss`).

Every tick the executor says when each fish served by another process was
last heard (`BusCheck`); the rules:

* **Bus lost** (none heard for ``[companion] bus_timeout_s``): logged once.
  While it lasts, a fish under way whose way ahead comes within reach of
  another fish's last known plan stops (POSHOLD), publishes the cells where
  it holds (state ``bus_lost``) and makes no replan.
* **Bus back**: it publishes where it holds again at once, listens
  `BUS_BACK_LISTEN_S` for the others' latest plans, then replans.
* **A fish not heard** while others may be: the fleet state keeps where it
  may have stopped (`silent_hold`) next to its last plan, and this fish's plan
  is checked against that at once; dropped when it is heard again.
"""

from __future__ import annotations

import math

from companion import bus
from companion.agent import events as ev
from companion.agent.hazards import Hazards
from companion.agent.memory import FishMemory, FishState
from companion.agent.voyage import Voyage
from companion.busloss import STOP_ALLOWANCE_S, ahead, bus_lost, silent, silent_hold, within_reach
from companion.config import FleetConfig
from companion.fleet import FleetState

# Wall seconds a fish whose bus is back waits before it replans: every fish repeats its latest plan
# every 2 s (`companion.agent.core.PLAN_REPEAT_S`), so by then it has heard what it missed.
BUS_BACK_LISTEN_S = 2.5


class BusWatch:
    """One fish's view of the bus (see the module docstring)."""

    def __init__(self, cfg: FleetConfig, mem: FishMemory, fleet: FleetState, hazards: Hazards, voyage: Voyage):
        self.mem, self.fleet, self.hazards, self.voyage = mem, fleet, hazards, voyage
        self.timeout_s = cfg.companion.bus_timeout_s
        self.lost = False
        self.silent: set[int] = set()

    def on_bus_check(self, e: ev.BusCheck) -> list:
        view = e.view
        if view.fleet_s is None:
            return []
        actions = self._silent_peers(view, e.heard)
        lost = bus_lost(e.heard, view.mono_s, self.timeout_s)
        if lost != self.lost:
            self.lost = lost
            if not lost:
                self.mem.log.info("bus back: fish heard again")
                return actions + self._back(view)
            self.mem.log.warning("bus lost: no other fish heard for %.1f s", view.mono_s - max(e.heard.values()))
        if lost and self.mem.state == FishState.RUNNING and self.mem.plan is not None:
            actions += self._hold_if_in_reach(view)
        return actions

    def _hold_if_in_reach(self, view: ev.VehicleView) -> list:
        own = ahead(self.mem.remaining_plan(view.fleet_s), view.fleet_s)
        other = within_reach(own, self.fleet.latest_plans(exclude=self.mem.fish.id), view.fleet_s)
        if other is None:
            return []
        return self.voyage.stop_and_hold(
            view, f"bus lost: fish {other.fish}'s last plan within reach; holding until the bus is back",
            FishState.BUS_LOST)

    def _back(self, view: ev.VehicleView) -> list:
        if self.mem.state != FishState.BUS_LOST:
            return []
        self.mem.observe_until = view.fleet_s + BUS_BACK_LISTEN_S * view.clock_rate
        self.mem.replan.request("bus back", view.mono_s, urgent_at=-math.inf, delay_s=BUS_BACK_LISTEN_S,
                                any_route=True)
        return [ev.PublishPlan(self.mem.plan, repeat=True)] + self.mem.set_state(
            view, FishState.HOLDING, f"bus back: replanning in {BUS_BACK_LISTEN_S:.1f} s")

    def _silent_peers(self, view: ev.VehicleView, heard: dict[int, float]) -> list:
        now = view.mono_s
        quiet = silent(heard, now, self.timeout_s)
        actions = []
        for fish in sorted(quiet - self.silent):
            held = self._held(view, fish)
            self.fleet.set_held(fish, held)
            self.mem.log.info("fish %d not heard for %.1f s: keeping clear of its last plan and of %d cells where "
                              "it may have stopped", fish, now - heard[fish], 0 if held is None else len(held.cells))
            if held is not None:
                actions += self.hazards.react_to(view, held)
        for fish in sorted(self.silent - quiet):
            self.fleet.set_held(fish, None)
            self.mem.log.info("fish %d heard again", fish)
        self.silent = quiet
        return actions

    def _held(self, view: ev.VehicleView, fish: int) -> bus.Plan | None:
        """Where a fish not heard may have stopped, from its last plan and its last pose."""
        plan = self.fleet.latest_plan(fish)
        if plan is None:
            return None
        pose, spec = self.fleet.latest_pose(fish), self.mem.spec
        if pose is not None and pose["stamp"] >= plan.stamp:
            since, at = float(pose["stamp"]), spec.ne_to_rc(*spec.latlon_to_ne(pose["lat"], pose["lon"]))
        else:
            since, at = plan.stamp, None
        until = since + (self.timeout_s + STOP_ALLOWANCE_S) * view.clock_rate
        return silent_hold(plan, since, at, until, spec)
