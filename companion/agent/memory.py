"""What one fish's decision core knows, shared by its parts: state, route, stops, counters, clocks of its own.

`FishCore` (the state machine), `Hazards` (what the map and the fleet say
about the way ahead) and `Voyage` (planning, the mission and what is
published of it) all read and change one `FishMemory`; none of them reads a
clock or a socket.
"""

from __future__ import annotations

import bisect
import collections
import dataclasses
import logging
import statistics
from enum import Enum

from companion import bus
from companion.agent import events as ev
from companion.agent.glitch import PositionCheck
from companion.agent.replan import ReplanScheduler
from companion.config import FishConfig, FleetConfig
from companion.conflict import Conflict, sliced
from companion.fleet import commit_until
from companion.grid import Cell, Point, cells_near
from companion.schedule import Schedule
from companion.track import TRACK_HALFWIDTH_CELLS, nearest_index

log = logging.getLogger("shoal.companion")

# A running fish that would swim more than this many cells (at its speed, on the fleet clock) in the
# time its latest planning and upload took stops first (POSHOLD) and plans from where it stands: on a
# slow link (10 % loss, 100 ms latency: 8 to 10 s for 30 items) it would otherwise swim on for metres
# along a plan the replan was made to leave, then turn back at speed, swinging wide, to the new
# mission's first waypoint. On a quiet link (tens of milliseconds) nothing changes.
SLOW_REPLAN_CELLS = 1.0
STOPS_KEPT = 5
# How long a replan takes to set the fish off (from the decision to the mission start's answer) is
# the median of the last this many. The steps' own times leave out the waits between them (each
# outcome reaches the fish's thread at its next tick): in a process serving 64 fish on 2 cores those
# added 0.9 s (median) to the 1.7 s that planning and the upload took, and routes timed from the sum
# of the steps set off late into the plans they were made round.
SET_OFF_KEPT = 5
# How late this fish hears the others' plans (fleet s from a plan's stamp to its decision on it: the
# publisher, the bus, the companion's queues) is the 90th percentile of the last this many plans heard.
# In a process serving 64 fish on 2 cores a plan is heard a second or two after it was made, where a
# quiet one takes a few hundredths; the fleet must keep clear of what the fish swims meanwhile too.
HEARD_KEPT = 20
# A conflict with a moving fish's plan farther ahead than the time this fish takes to change course and
# this many fleet seconds more is not replanned for yet: in a crowd that fish plans again every few
# seconds, and a replan for each of its plans ran down the priority order (half the conflicts a 64-fish
# fleet replanned for were 12 s or more ahead). The fleet checks find it again as it comes closer.
LATER_CONFLICT_S = 12.0
HEARD_MAX_S = 10.0  # a longer delay is a clock that disagrees (`companion.clocks`), not a slow fish


class FishState(str, Enum):
    """The agent's state, as ``shoal.status/1`` and ``shoal.pose/1`` publish it."""

    CONNECTING = "connecting"
    WAITING_POSITION = "waiting_position"
    RUNNING = "running"
    HOLDING = "holding"
    REACHED = "reached"
    LOST = "lost"
    BUS_LOST = "bus_lost"  # stopped: the bus is lost and another fish's last plan is within reach


class FishLog(logging.LoggerAdapter):
    """Every line of a fish's agent starts with ``fish <id>:`` (tools read the log by it)."""

    def process(self, msg, kwargs):
        return f"fish {self.extra['fish']}: {msg}", kwargs


@dataclasses.dataclass
class Route:
    """The mission the fish swims and what was published of it (a still plan has no track)."""

    plan: bus.Plan
    track: list[Cell]  # cells the mission sweeps (the band round its segments)
    schedule: Schedule | None  # when the fish should be at each waypoint
    last_seq: int  # the mission's last item
    items: tuple[Point, ...] = ()  # where each item of the mission is, (row, col) by seq; item 0 is home's


class FishMemory:
    """One fish's state of mind (see the module docstring)."""

    def __init__(self, cfg: FleetConfig, fish: FishConfig, seq: int):
        """``seq``: the first plan seq; the UNIX time in ms, so it rises across companion restarts too
        (other fish drop a plan whose seq is not above the one they hold)."""
        self.fish = fish
        self.spec = cfg.grid
        self.fleet_name = cfg.fleet
        self.goal: Cell = fish.goal
        self.log = FishLog(log, {"fish": fish.id})
        self.sec_per_cell = self.spec.cell_m / fish.speed_mps
        self.margin_s = cfg.companion.safety_margin_s
        self.replan = ReplanScheduler(cfg.companion.replan_debounce_s, cfg.companion.max_replans_per_min)
        self.state, self.detail = FishState.CONNECTING, ""
        self.seq = seq
        self.route: Route | None = None
        self.replans = self.sonar_rejected = self.sonar_skipped = 0
        self.last = {"pose": 0.0, "plan": 0.0, "status": 0.0, "moving": 0.0, "fleet": 0.0}  # when each was last done
        self.stopped = False  # put in POSHOLD by the companion (its heartbeat may not say so yet)
        self.observe_until = 0.0  # fleet time: a stopped fish replans only after watching until then
        self.round_moving = True  # the plan keeps out of moving obstacles' predicted cells
        self.planned_round: dict[str, int] | None = None  # the plans (fish -> seq) the current route keeps clear of
        self.plan_repeats = 0  # how often the latest plan was published again (`PLAN_REPEAT_S`)
        self.took = {"plan": 0.0, "upload": 0.0, "start": 0.0}  # wall seconds the latest of each took
        self.stops_took: collections.deque[float] = collections.deque(maxlen=STOPS_KEPT)  # the mode changes
        self.set_off_took: collections.deque[float] = collections.deque(maxlen=SET_OFF_KEPT)  # `setting_off_s`
        self.heard_late: collections.deque[float] = collections.deque(maxlen=HEARD_KEPT)  # `hear_s`
        self.clock: dict | None = None  # published in every status (`companion.agent.clockwatch`)
        self.position_check = PositionCheck(self.spec, fish.speed_mps, self.log)

    @property
    def plan(self) -> bus.Plan | None:
        return None if self.route is None else self.route.plan

    def cell(self, view: ev.VehicleView) -> Cell:
        p = view.state.position
        return self.spec.latlon_to_cell(p.lat, p.lon)

    def mission_points(self, items) -> tuple[Point, ...]:
        """Where each of the mission ``items`` lies, fractional (row, col), by seq."""
        return tuple(self.spec.ne_to_rc(*self.spec.latlon_to_ne(i.lat, i.lon)) for i in items)

    def position(self, view: ev.VehicleView) -> Point:
        """The fish's fractional (row, col)."""
        p = view.state.position
        return self.spec.ne_to_rc(*self.spec.latlon_to_ne(p.lat, p.lon))

    def cells_here(self, view: ev.VehicleView) -> set[Cell]:
        """The cells the fish stands in: its own and those within `TRACK_HALFWIDTH_CELLS` of where it is
        (it may be anywhere in its cell), on the grid."""
        return {c for c in cells_near(self.position(view), TRACK_HALFWIDTH_CELLS) if self.spec.contains(c)}

    def coasting(self, view: ev.VehicleView) -> set[Cell]:
        """The cells of its moving plan a running fish still swims while a stop takes effect (`stop_s`;
        on a lossy link, seconds)."""
        plan = self.plan
        if plan is None or not plan.moving or self.stopped:
            return set()
        # a cell more: the fish is anywhere in its cell, and the band reaches past where it stops
        coast_s = self.stop_s() * view.clock_rate + self.sec_per_cell
        k = nearest_index(self.cell(view), plan.cells)
        return {c for c, t in zip(plan.cells[k:], plan.times[k:]) if t - plan.times[k] <= coast_s}

    def beyond_here(self, view: ev.VehicleView, plan: bus.Plan) -> bus.Plan:
        """``plan`` from its first cell that is not one the fish stands in (`cells_here`), or its last cell."""
        here = self.cells_here(view)
        k = 0
        while k + 1 < len(plan.cells) and plan.cells[k] in here:
            k += 1
        return sliced(plan, k)

    def remaining_track(self, view: ev.VehicleView) -> list[Cell]:
        track = self.route.track if self.route is not None else []
        return track[nearest_index(self.cell(view), track):] if track else []

    def remaining_plan(self, fleet_s: float) -> bus.Plan:
        """The plan from the cell the fish is in at ``fleet_s`` by its times on."""
        times = self.plan.times
        return sliced(self.plan, min(bisect.bisect_left(times, fleet_s, 1), len(times)) - 1)

    def set_state(self, view: ev.VehicleView, state: FishState, detail: str) -> list:
        self.state, self.detail = state, detail
        self.log.info("%s (%s)", state.value, detail)
        return [self.status(view)]

    def status(self, view: ev.VehicleView) -> ev.PublishStatus:
        """On every state change, and every `STATUS_PERIOD_S` with fresh counters (the monitor shows them)."""
        self.last["status"] = view.mono_s
        return ev.PublishStatus(self.state.value, self.detail, self.replans, self.sonar_rejected, self.sonar_skipped,
                                self.clock)

    def replan_swims(self, clock_rate: float) -> float:
        """Cells the fish would swim on in the time its latest planning and upload took."""
        return (self.took["plan"] + self.took["upload"]) * clock_rate / self.sec_per_cell

    def react_s(self, clock_rate: float) -> float:
        """Fleet seconds the fish takes to change course after another fish plans into its way (every
        plan it publishes says so, `companion.fleet.committed`): it hears of the plan (`hear_s`), waits
        the debounce, then stops when its replans are slow (`SLOW_REPLAN_CELLS`, `stop_s`), else
        plans, uploads and starts."""
        if self.replan_swims(clock_rate) > SLOW_REPLAN_CELLS:
            course = (self.replan.debounce_s + self.stop_s()) * clock_rate
        else:
            course = self.course_change_s(clock_rate)
        return round(self.hear_s() + course, 1)

    def course_change_s(self, clock_rate: float) -> float:
        """Fleet seconds from deciding to replan until the fish swims the new plan: the debounce, then
        `setting_off_s`."""
        return self.replan.debounce_s * clock_rate + self.setting_off_s(clock_rate)

    def setting_off_s(self, clock_rate: float) -> float:
        """Fleet seconds from starting to plan until the fish swims the new plan: the median of its last
        `SET_OFF_KEPT` replans, or before the first, planning, upload and start as long as each took."""
        if self.set_off_took:
            return statistics.median(self.set_off_took) * clock_rate
        t = self.took
        return (t["plan"] + t["upload"] + t["start"]) * clock_rate

    def replan_for_conflict(self, view: ev.VehicleView, reason: str, c: Conflict, moving: bool) -> None:
        """Ask for a replan for ``c``, a conflict with a plan this fish respects, unless it is with a moving
        fish's plan farther ahead than `LATER_CONFLICT_S` past the time a new course takes."""
        if moving and c.t - view.fleet_s > self.course_change_s(view.clock_rate) + LATER_CONFLICT_S:
            return
        self.replan.request_for_conflict(reason, c.t, view.mono_s)

    def heard(self, plan: bus.Plan, fleet_s: float | None) -> None:
        """Another fish's plan, just heard from the bus at ``fleet_s``: how late (`hear_s`)."""
        if fleet_s is not None and 0.0 <= fleet_s - plan.stamp <= HEARD_MAX_S:
            self.heard_late.append(fleet_s - plan.stamp)

    def hear_s(self) -> float:
        """How late this fish hears the others' plans (`HEARD_KEPT`), fleet seconds; 0 before the first."""
        late = sorted(self.heard_late)
        return late[int(0.9 * (len(late) - 1))] if late else 0.0

    def stop_s(self) -> float:
        """Wall seconds a stop may take: the longest of the last `STOPS_KEPT` (on a lossy link one
        resent command makes a stop take seconds where the one before took a fifth of one), or
        before the first, as long as the mission start took."""
        return max(self.stops_took) if self.stops_took else self.took["start"]

    def publish(self, view: ev.VehicleView, plan: bus.Plan) -> ev.PublishPlan:
        """Publish the route's plan, with the fish's reaction time (`react_s`)."""
        plan = dataclasses.replace(plan, react_s=min(self.react_s(view.clock_rate), bus.MAX_REACT_S))
        self.route.plan = plan
        self.last["plan"], self.plan_repeats = view.mono_s, 0
        return ev.PublishPlan(plan)

    def next_seq(self) -> int:
        self.seq += 1
        return self.seq

    def commit_until(self, fleet_s: float) -> float:
        return commit_until(fleet_s, self.sec_per_cell)

    def replan_commit_until(self, view: ev.VehicleView) -> float:
        """`commit_until` for a replan: the others hear of the new plan only once it is made, uploaded and
        started (as long as this fish's last took); what they swim until they can react counts from then."""
        return self.commit_until(view.fleet_s + self.course_change_s(view.clock_rate))
