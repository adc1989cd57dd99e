"""One fish's decision core: events and the time in (`companion.agent.events`), actions out.

States (`FishState`)::

    CONNECTING --heartbeat--> WAITING_POSITION --position--> resume the vehicle's mission, or wait for
        the first plans of the fish that outrank it (at most START_WAIT_S), then plan --> RUNNING
    RUNNING --obstacle, conflict, off path, late--> replan --> RUNNING
    RUNNING --at the goal--> REACHED
    RUNNING, HOLDING --no path--> HOLDING --map changes, the way opens--> replan
    any --vehicle silent--> LOST --link back--> the state before (a replan if it was moving or holding)
    RUNNING --bus lost, another fish's last plan within reach--> BUS_LOST --bus back--> HOLDING, replan

The core holds no socket, thread or clock: each event carries the vehicle as
the link saw it and both clocks (`VehicleView`). Its parts: `Hazards` (the
map, moving obstacles and other fish's plans), `Geofence` (the vehicle's fence
on the chart), `Voyage` (planning, the mission, what is published),
`Guard` (the last line: a fish about to come too close to another stops),
`Diagnostics` (why a fish does not get going: no heartbeat, no position, AUTO
refused), `BusWatch` (a bus that is lost, fish that are not heard),
`ClockWatch` (the other fish's clocks), `FishMemory` (what they share). The rules live
with their models: fleet rules in `companion.fleet`, moving obstacles in
`companion.world`, the swept track in `companion.track`, replan timing in
`companion.agent.replan`, planning fallbacks in `companion.agent.planning`.
"""

from __future__ import annotations

import math

import numpy as np

from companion import bus, compact
from companion.agent import events as ev
from companion.agent.buswatch import BusWatch
from companion.agent.clockwatch import ClockWatch
from companion.agent.diagnose import Diagnostics
from companion.agent.geofence import Geofence
from companion.agent.guard import Guard
from companion.agent.hazards import FLEET_CHECK_S, Hazards
from companion.agent.memory import FishMemory, FishState
from companion.agent.voyage import Voyage
from companion.config import FishConfig, FleetConfig
from companion.conflict import Conflict, first_conflict
from companion.fleet import FleetState, check_margin
from companion.mavlink import MODE_AUTO
from companion.track import distance_to_track, nearest_index
from companion.world import Change, WorldView

POSE_PERIOD_S = 0.5
PLAN_REPEAT_S = 2.0
STATUS_PERIOD_S = 5.0
REACHED_RADIUS_CELLS = 0.5
# The first plan waits for the plans of the fish that outrank this one (`FleetState.waiting_for`),
# at most this long (monotonic seconds), then for those that are up, each at most this long from when
# it came first in line: a fish that is offline does not keep the fleet in port, and 64 fish that set
# off one after the other, seconds apart on a loaded machine, still set off in order.
START_WAIT_S = 15.0
RESUME_DOWNLOAD_S = 10.0
# A fish waiting for its turn plans at once when another fish's plan comes through where it waits this
# soon (fleet seconds): time to plan, upload on a loaded machine (up to 10 s), set off and swim clear.
JUMP_QUEUE_S = 30.0
# A fish more than this share of the safety margin late or early (measured on its waypoint
# schedule) republishes its plan re-timed: with every fish within it of its published plan, plans
# that keep CONFLICT_TOLERANCE of the margin apart keep the fish 0.6 - 2/6 = 0.27 margins apart
# (0.8 s, 0.64 m at 0.8 m/s, for the default 3 s).
RETIME_SHARE = 1 / 6
RETIME_MIN_S = 0.1


class FishCore:
    """Everything the companion decides for one fish (see the module docstring)."""

    def __init__(self, cfg: FleetConfig, fish: FishConfig, chart: np.ndarray | None, fleet: FleetState,
                 seq: int):
        """``seq``: the first plan seq (`FishMemory`)."""
        self.cfg, self.fleet = cfg, fleet
        self.mem = FishMemory(cfg, fish, seq)
        self.world = WorldView(cfg.grid, chart)
        self.hazards = Hazards(cfg, self.mem, self.world, fleet)
        self.guard = Guard(self.mem, fleet)
        self.voyage = Voyage(cfg, self.mem, self.world, fleet, self.guard)
        self.geofence = Geofence(cfg, self.mem, self.world, self.hazards)
        self.diagnostics = Diagnostics(self.mem, cfg.companion.position_timeout_s, cfg.companion.auto_timeout_s)
        self.buswatch = BusWatch(cfg, self.mem, fleet, self.hazards, self.voyage)
        self.clockwatch = ClockWatch(self.mem, fleet, self.hazards)
        self._before_lost = FishState.CONNECTING
        self.start_by: float | None = None  # monotonic: waiting to plan the first route until then at most
        self._head: tuple[int | None, float] = (None, 0.0)  # the first fish in line ahead, and since when (monotonic)
        self._skipped: set[int] = set()  # fish ahead no longer waited for
        # id -> (another fish's plan, its first conflict with where this fish waits) (`_coming_through`)
        self._through: dict[int, tuple[bus.Plan, Conflict | None]] = {}
        h, v = self.hazards, self.voyage
        self._handlers = {
            ev.HeartbeatHeard: self._on_heartbeat, ev.PositionValid: self._on_position_valid,
            ev.MissionDownloaded: self._on_mission_downloaded, ev.LinkCheck: self._on_link_check,
            ev.SonarReadings: h.on_sonar, ev.ObstaclesHeard: h.on_obstacles_heard, ev.PlanHeard: h.on_plan_heard,
            ev.ClockTick: self._on_clock, ev.PeriodicTick: self._on_periodic,
            ev.Planned: v.on_planned, ev.Uploaded: v.on_uploaded, ev.StartPrepared: self._on_prepared,
            ev.MissionStarted: self._on_started,
            ev.Stopped: v.on_stopped, ev.FenceDownloaded: self.geofence.on_downloaded,
            ev.ConnectWaiting: self.diagnostics.on_connect_waiting,
            ev.BusCheck: self.buswatch.on_bus_check, ev.PoseHeard: self._on_pose_heard,
            ev.GuardTripped: self.guard.on_tripped,
        }

    @property
    def state(self) -> FishState:
        return self.mem.state

    @property
    def plan(self) -> bus.Plan | None:
        return self.mem.plan

    def handle(self, event) -> list:
        """Decide on one event; the actions to carry out, in order."""
        return self._handlers[type(event)](event)

    @property
    def lost(self) -> bool:
        return self.mem.state == FishState.LOST

    def _on_heartbeat(self, e: ev.HeartbeatHeard) -> list:
        self.mem.log.info("connected: heartbeat from sysid %d", self.mem.fish.id)
        # a new link: nothing under way on the one before comes back, and a rebooted vehicle may refuse AUTO
        self.voyage.working, self.voyage.auto_accepted = None, False
        self.diagnostics.connected("heartbeat")
        return self.mem.set_state(e.view, FishState.WAITING_POSITION, "waiting for a valid position and home")

    def _on_position_valid(self, e: ev.PositionValid) -> list:
        """Resume the vehicle's mission when it is swimming one (`resume`), else wait to plan."""
        self.mem.log.info("position valid at cell %s", list(self.mem.cell(e.view)))
        self.diagnostics.connected("position")
        self.start_by = None
        own = self.fleet.latest_plan(self.mem.fish.id)
        self.mem.seq = max(self.mem.seq, own.seq if own else 0)
        fence = self.geofence.first_read(e.view)  # charted before the mission is resumed or planned
        st = e.view.state
        if st.armed and st.custom_mode == MODE_AUTO:
            return fence + [ev.DownloadMission(RESUME_DOWNLOAD_S)]
        return fence + self._wait_to_start(e.view)

    def _on_pose_heard(self, e: ev.PoseHeard) -> list:
        return self.hazards.on_pose_heard(e) + self.clockwatch.on_pose_heard(e)

    def _on_prepared(self, e: ev.StartPrepared) -> list:
        if e.error is not None:
            self.diagnostics.on_start_failed(e)
        return self.voyage.on_prepared(e)

    def _on_started(self, e: ev.MissionStarted) -> list:
        """The new route set off: what was asked about the one before while it was made is moot; the new
        one is checked against the fleet (`Voyage.on_started`) and the obstacles found meanwhile."""
        if e.auto_set:
            self.diagnostics.connected("AUTO")
        if e.error is not None:
            self.diagnostics.on_start_failed(e)
            return self.voyage.on_started(e)
        self.mem.replan.forget_route()
        actions = self.voyage.on_started(e)
        found = self.world.blocked_since(self.voyage.planned_at)
        if found and self.mem.state == FishState.RUNNING:
            actions += self.hazards.on_map_change(e.view, Change(blocked=found), "found while the route was made")
        return actions

    def _wait_to_start(self, view: ev.VehicleView) -> list:
        self.start_by = view.mono_s + START_WAIT_S
        waiting = self.fleet.waiting_for(self.mem.fish.id)
        self._head, self._skipped = (None, view.mono_s), set()
        if waiting:
            self.mem.log.info("first plan after those of fish %s", ", ".join(map(str, waiting)))
        return []

    def _on_mission_downloaded(self, e: ev.MissionDownloaded) -> list:
        if e.error is not None:
            self.mem.log.warning("cannot download the vehicle's mission (%s): planning afresh", e.error)
            return self._wait_to_start(e.view)
        return self.voyage.resume(e.view, list(e.items)) or self._wait_to_start(e.view)

    def _check_start(self, view: ev.VehicleView) -> None:
        """Plan the first route once every fish that outranks this one has a plan.

        After `START_WAIT_S` only the fish that are up (heard from, on the bus)
        are waited for, and the first of them in line only `START_WAIT_S` from
        when it came first, then no longer: one fish offline or slow to get
        going must not keep the others in port, nor make all those behind it
        time out together and plan at once, each without the others' plans.
        """
        now = view.mono_s
        live = now >= self.start_by
        waiting = [f for f in self.fleet.waiting_for(self.mem.fish.id, live_only=live) if f not in self._skipped]
        if waiting and waiting[0] != self._head[0]:
            self._head = (waiting[0], now)
        if waiting and live and now - self._head[1] >= START_WAIT_S:
            self.mem.log.warning("no plan from fish %d in %.0f s: not waiting for it any longer",
                                 waiting[0], now - self._head[1])
            self._skipped.add(waiting.pop(0))
            self._head = (waiting[0] if waiting else None, now)
        coming = self._coming_through(view) if waiting else None
        if coming is not None:
            # no plan is made round a fish that has none: waiting for its turn, it would be run into
            self.mem.log.info("planning before fish %s: %s", ", ".join(map(str, waiting)), coming)
            waiting = []
        if waiting:
            return
        self.start_by, self._through = None, {}
        self.mem.replan.request("start", now=0.0, urgent_at=-math.inf, any_route=True)

    def _coming_through(self, view: ev.VehicleView) -> Conflict | None:
        """The first conflict, within `JUMP_QUEUE_S`, of another fish's plan with where this fish waits for
        its first plan (the cells round it, for good), or None: in a fleet that swaps places, the first
        fish come to the cells where the last ones wait, long before those are due to plan on a loaded
        machine. (Not at once for a conflict further off: setting off in order spreads the fleet out.)"""
        if view.fleet_s is None or view.state.position is None:
            return None
        still, found = None, []
        for other in self.fleet.latest_plans(exclude=self.mem.fish.id):
            if not other.moving:
                continue
            known = self._through.get(id(other))
            if known is None or known[0] is not other:  # the fish does not move: one check per plan
                still = still or self._waiting_plan(view)
                known = self._through[id(other)] = (other, first_conflict(still, other, check_margin(self.mem.margin_s)))
            if known[1] is not None and known[1].t - view.fleet_s <= JUMP_QUEUE_S:
                found.append(known[1])
        return min(found, key=lambda c: c.t, default=None)

    def _waiting_plan(self, view: ev.VehicleView) -> bus.Plan:
        """Where this fish waits, as a still plan: the cells round it, from now on, for good."""
        return bus.still_plan(self.cfg.fleet, self.mem.fish.id, 0, view.fleet_s, "holding", self.mem.cell(view),
                              self.mem.cells_here(view), self.mem.goal, self.mem.spec, 0)

    def _on_link_check(self, e: ev.LinkCheck) -> list:
        """Lost -> back and back; a fish that was moving replans when it is back."""
        if e.view.lost and self.mem.state != FishState.LOST:
            self._before_lost = self.mem.state
            return self.mem.set_state(e.view, FishState.LOST, "link lost: vehicle silent")
        if not e.view.lost and self.mem.state == FishState.LOST:
            if self._before_lost in (FishState.RUNNING, FishState.HOLDING):
                self.mem.replan.request("link back", now=e.view.mono_s, urgent_at=-math.inf, any_route=True)
            return self.mem.set_state(e.view, self._before_lost, "link back")
        if not e.view.lost and e.view.state.position is not None:
            self.mem.position_check.update(e.view.state.position, e.view.mono_s, e.view.clock_rate)
        return []

    def _on_clock(self, e: ev.ClockTick) -> list:
        view = e.view
        if self.start_by is not None:
            self._check_start(view)
        # no fence download while a replan is under way: the link takes one transfer at a time, and the
        # upload would wait for it
        pending = self.voyage.pending
        actions = [] if self.voyage.working else self.geofence.due(view, None if pending is None else len(pending.items))
        if self.mem.position_check.suspect:
            return actions  # nothing is decided on a position that jumped (`companion.agent.glitch`)
        if self.mem.state == FishState.RUNNING:
            actions += self._check_progress(view)
            if self.mem.state == FishState.RUNNING:
                self.hazards.check_moving(view)
                actions += self.voyage.watch_upload(view)
        # a fish holding for the bus replans when the bus is back (`BusWatch`)
        # one replan under way at a time: the next is taken once it has set off (or failed)
        due = self.mem.replan.take(view.mono_s, view.fleet_s) if (
            view.fleet_s >= self.mem.observe_until and self.mem.state != FishState.BUS_LOST
            and self.voyage.working is None) else None
        if due is not None:
            self.hazards.doubt_goal(view)
            actions += self.voyage.start_replan(view, *due)
        return actions

    def _on_periodic(self, e: ev.PeriodicTick) -> list:
        view, now = e.view, e.view.mono_s
        actions = []
        if self.mem.plan is not None and now - self.mem.last["plan"] >= PLAN_REPEAT_S:
            # the same plan again (same seq): JSON subscribers that joined, or whose link came up, since
            # it was first published have it without a query (a peer reconnects seconds after a restart);
            # readers drop the duplicate. The compact form repeats once at most (`companion.thinbus`)
            self.mem.last["plan"] = now
            self.mem.plan_repeats += 1
            actions.append(ev.PublishPlan(self.mem.plan, repeat=self.mem.plan_repeats))
        if now - self.mem.last["fleet"] >= FLEET_CHECK_S:
            self.mem.last["fleet"] = now
            actions += self.hazards.recheck_fleet(view)
        elif self.voyage.working is not None:
            actions += self.hazards.recheck_still(view)
        if now - self.mem.last["status"] >= STATUS_PERIOD_S:
            actions.append(self.mem.status(view))
        to_bus = now - self.mem.last["pose"] >= POSE_PERIOD_S
        st = view.state
        if st.position is not None and view.fleet_s is not None and not self.mem.position_check.suspect:
            actions.append(ev.PublishPose(bus.pose_payload(
                self.cfg.fleet, self.mem.fish.id, view.fleet_s, st.position, st.heading_deg, self.mem.cell(view),
                self.mem.state.value, view.lost, st.armed, st.custom_mode), to_bus=to_bus))
        if to_bus:
            self.mem.last["pose"] = now
        return actions

    def _check_progress(self, view: ev.VehicleView) -> list:
        """Arrival; then the schedule and the distance off the track."""
        st = view.state
        n, e = self.mem.spec.latlon_to_ne(st.position.lat, st.position.lon)
        gn, ge = self.mem.spec.cell_center_ne(self.mem.goal)
        last = self.mem.route.last_seq
        # MISSION_ITEM_REACHED of the last item may have gone by before this link existed (a restart):
        # the current item being the last one counts too
        done = (st.last_reached is not None and st.last_reached >= last) or (
            st.mission_current is not None and st.mission_current >= last)
        # not while a new route is under way: it would take the fish off again once it is uploaded
        if math.hypot(n - gn, e - ge) <= REACHED_RADIUS_CELLS * self.mem.spec.cell_m and done and \
                self.voyage.working is None:
            return self.voyage.reached(view)
        actions = self._check_schedule(view)
        off = distance_to_track(self.mem.spec.ne_to_rc(n, e), self.mem.remaining_track(view) or self.mem.route.track)
        if off * self.mem.spec.cell_m > self.cfg.companion.off_path_margin_m:
            self.mem.replan.request(f"off path by {off * self.mem.spec.cell_m:.1f} m at {list(self.mem.cell(view))}",
                                view.mono_s, urgent_at=-math.inf)
        return actions

    def _check_schedule(self, view: ev.VehicleView) -> list:
        """Republish the plan shifted in time when the fish runs late or early by `RETIME_SHARE` of the margin.

        The vehicle slows in turns and meets currents, so its real schedule
        drifts from the planned one; the fleet reserves against what is published.
        """
        now = view.fleet_s
        plan = self.mem.plan
        k = nearest_index(self.mem.cell(view), plan.cells)
        lag = self.mem.route.schedule.lag(self.mem.position(view), now)
        if abs(lag) <= max(RETIME_SHARE * self.mem.margin_s, RETIME_MIN_S) or k + 1 >= len(plan.cells):
            return []
        self.mem.route.schedule.shifted(lag)
        # the stops re-timed, not the cells: receivers of the compact form sweep the same track from them
        self.mem.route.plan = compact.retimed(plan, self.mem.next_seq(), now, lag, skip=k)
        actions = [self.mem.publish(view, self.mem.route.plan)]
        self.voyage.replan_if_conflicting(view, f"running {lag:+.1f} s off schedule")
        return actions
