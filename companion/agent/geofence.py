"""The vehicle's geofence as charted obstacles: when to download it, and what a new one changes.

The fence an operator put on the vehicle (QGroundControl, MAVProxy's ``fence``
module) is read with the mission protocol (`DownloadFence`):

* once the position is valid, before the first plan;
* again every ``[companion] fence_poll_s`` (monotonic) and whenever
  MISSION_CURRENT reports another mission size than that of the mission the
  companion uploaded last: ground stations upload mission and fence
  together, and the MAVLink in use has no fence-changed signal (the
  companion's own uploads change the size at most replans: a download after
  each, on a crowded link, held the fish's thread for seconds);
* a download that fails is logged and tried again at the next poll.

The first read is made on the fish's thread, the plan waits for it; the
others on a thread of their own while the fish goes on: a download on a
crowded link took seconds, and the fish heard nothing meanwhile (64 fish
polling every 10 s made six downloads a second).

A fence whose items differ from those charted is checked
(`companion.fence.fence_areas`); one that does not describe areas is refused
with one log line, and the map keeps the fence it had. A good one is
rasterised (`companion.areas.rasterise`: exclusion areas, and everything outside
the inclusion areas) and replaces the fence in the chart
(`WorldView.set_fence`); the cells that changed are published like sonar
finds, so the fleet plans round them too, and a fish under way or holding
replans (one whose track runs into the new cells first stops, as for an
obstacle close ahead).
"""

from __future__ import annotations

import math

from companion.agent import events as ev
from companion.agent.hazards import Hazards
from companion.agent.memory import FishMemory, FishState
from companion.areas import rasterise
from companion.config import FleetConfig
from companion.fence import FenceError, fence_areas
from companion.world import WorldView

FENCE_TIMEOUT_S = 5.0
"""A fence download taking longer is given up (the agent waits for it); the next poll tries again."""


class Geofence:
    """One fish's view of its vehicle's fence (see the module docstring)."""

    def __init__(self, cfg: FleetConfig, mem: FishMemory, world: WorldView, hazards: Hazards):
        self.cfg, self.mem, self.world, self.hazards = cfg, mem, world, hazards
        self.items: tuple | None = None  # the fence charted; None before the first good download
        self._refused: tuple | None = None  # the last fence refused, so that a poll does not log it again
        self._next_read_s = math.inf
        self._mission_total: int | None = None

    def first_read(self, view: ev.VehicleView) -> list:
        """The fence download before the first plan."""
        self._mission_total = view.state.mission_total
        return self._read(view, meanwhile=False)

    def due(self, view: ev.VehicleView, own_items: int | None = None) -> list:
        """A download when the poll period has passed or the vehicle's mission changed size to another
        than ``own_items``, the items of the mission this companion uploaded last (MISSION_CURRENT
        counts them with home or without it, as autopilots differ)."""
        total = view.state.mission_total
        ours = own_items is not None and total in (own_items, own_items - 1)
        changed = total != self._mission_total and self._mission_total is not None and not ours
        self._mission_total = total if total is not None else self._mission_total
        if changed or view.mono_s >= self._next_read_s:
            return self._read(view, meanwhile=True)
        return []

    def _read(self, view: ev.VehicleView, meanwhile: bool) -> list:
        poll = self.cfg.companion.fence_poll_s
        self._next_read_s = view.mono_s + poll if poll > 0 else math.inf
        return [ev.DownloadFence(FENCE_TIMEOUT_S, meanwhile)]

    def on_downloaded(self, e: ev.FenceDownloaded) -> list:
        if e.error is not None:
            self.mem.log.warning("cannot download the vehicle's fence (%s): the map keeps the fence it had", e.error)
            return []
        items = tuple(e.items)
        if items == self.items or items == self._refused:
            return []
        try:
            areas = fence_areas(items)
        except FenceError as exc:
            self._refused = items
            self.mem.log.error("vehicle's fence refused, the map keeps the fence it had: %s", exc)
            return []
        self._refused, self.items = None, items
        change = self.world.set_fence(rasterise(areas, self.mem.spec))
        self.mem.log.info("fence of %d items: %s; %d cells charted, %d freed", len(items),
                          ", ".join(a.describe() for a in areas) or "none", len(change.blocked), len(change.cleared))
        if not change:
            return []
        actions = [ev.PublishObstacles(frozenset(change.blocked), frozenset(change.cleared))]
        if self.mem.state not in (FishState.RUNNING, FishState.HOLDING):
            return actions  # nothing planned yet: the first plan sees the fence
        actions = self.hazards.on_map_change(e.view, change, source="fence") + actions
        self.mem.replan.request("the vehicle's fence changed", e.view.mono_s, any_route=True)
        return actions
