"""A fish's voyage: plan, upload, start, and publish the route it really swims; hold or arrive.

The route the planner finds starts at the centre of the fish's cell, but the
fish swims on while it is planned and uploaded: the mission goes straight on
from where the fish is unless that line is not clear (then back through its
start cell's centre), and the published track starts where the fish sets off,
timed from when it does. A fish that swam on into a blocked line during the
upload stops and plans again; one with no path holds (POSHOLD) and publishes
the cells round where it stands, for good.

Planning and the upload take from a fraction of a second to seconds, and the
fish goes on meanwhile: it hears the fleet, reads its sonar and stops for what
comes in its way (`companion.agent.executor` carries both out on a thread of
their own). One replan is under way at a time (``working``); a fish that lost
the bus meanwhile does not set off on the new route.
"""

from __future__ import annotations

import dataclasses
import math

from companion import bus, compact
from companion.agent import events as ev
from companion.agent.guard import Guard
from companion.agent.memory import SLOW_REPLAN_CELLS, FishMemory, FishState, Route
from companion.config import FleetConfig
from companion.conflict import first_conflict
from companion.fleet import FleetState, check_margin
from companion.grid import Cell, Point, cell_of, cells_near, centre, clear_line, path_length
from companion.mavlink import MODE_AUTO
from companion.mavlink.mission import MissionItem, waypoint_items
from companion.planner import PlanResult
from companion.schedule import Schedule
from companion.track import (TRACK_HALFWIDTH_CELLS, along_route, hold_times, stops, timed_track,
                             waypoint_times)
from companion.world import WorldView


@dataclasses.dataclass(frozen=True)
class Pending:
    """A plan on its way to the vehicle: uploaded, then started."""

    result: PlanResult
    waypoints: list[Cell]
    via_start: bool
    items: tuple[MissionItem, ...]


class Voyage:
    """One fish's planning and mission steps (see the module docstring)."""

    def __init__(self, cfg: FleetConfig, mem: FishMemory, world: WorldView, fleet: FleetState, guard: Guard):
        self.cfg, self.mem, self.world, self.fleet, self.guard = cfg, mem, world, fleet, guard
        self.pending: Pending | None = None
        self.working: str | None = None  # "planning" or "uploading" while a replan is under way
        self.planned_at = 0.0  # fleet time the route under way was planned from (`FishCore`)
        self.began = 0.0  # monotonic s the replan under way was decided (`FishMemory.setting_off_s`)
        self.prepared_s = 0.0  # wall s the start's first step took (`on_prepared`)
        self.auto_accepted = False  # AUTO was accepted on this link
        self.announced = False  # the route under way went out before AUTO (`on_prepared`)
        self.set_off: tuple[Point, float] = ((0.0, 0.0), 0.0)  # where the route under way set off, how late (s)

    def start_replan(self, view: ev.VehicleView, reason: str, urgent: bool) -> list:
        """Plan from the current cell; a non-urgent replan waits while the rate limit is reached."""
        if not self.mem.replan.admit(reason, urgent, view.mono_s):
            self.mem.log.warning("replan (%s) deferred: %d replans in the last minute", reason, len(self.mem.replan.recent))
            return []
        start = self.mem.cell(view)
        if reason != "start":
            self.mem.replans += 1
        self.mem.log.info("replan: %s (from %s)", reason, list(start))
        if not self.mem.spec.contains(start):
            self.mem.log.error("fish is off the grid at %s: cannot plan", list(start))
            return self._hold(view, start, "cannot plan")
        actions = self._stop_if_slow(view)
        respected = self.fleet.plans_to_respect(self.mem.fish.id, view.mono_s, commit_until=self.mem.replan_commit_until(view))
        self.mem.planned_round = {str(p.fish): p.seq for p in respected}
        self.working, self.planned_at, self.began = "planning", view.fleet_s, view.mono_s
        # timed from when the fish will set off (`setting_off_s`): a route timed from now was shifted by
        # that much at the start (seconds on a loaded companion), out of the gaps between the plans it
        # was made round, and replanned again at once
        depart = view.fleet_s + self.mem.setting_off_s(view.clock_rate)
        return actions + [ev.PlanRoute(start, self.mem.goal, depart, tuple(respected), self.guard.keep_off(view))]

    def _stop_if_slow(self, view: ev.VehicleView) -> list:
        """Stop first when the replan would take long enough to swim `SLOW_REPLAN_CELLS`; the held
        cells are published, so the fleet plans round where the fish really waits."""
        took = self.mem.took["plan"] + self.mem.took["upload"]
        swum = self.mem.replan_swims(view.clock_rate)
        if self.mem.state != FishState.RUNNING or self.mem.stopped or swum <= SLOW_REPLAN_CELLS:
            return []
        return self.stop_and_hold(view, f"the last replan took {took:.1f} s ({swum:.1f} cells of swimming): "
                                        "stopping first", FishState.HOLDING)

    def _given_up(self, step: str) -> bool:
        """Whether the route under way is dropped before ``step``: the fish stopped for the bus meanwhile
        (it replans when the bus is back)."""
        self.working = None
        lost = self.mem.state == FishState.BUS_LOST
        if lost:
            self.mem.log.info("the new route is not %s: holding for the bus", step)
        return lost

    def on_planned(self, e: ev.Planned) -> list:
        if self._given_up("uploaded"):
            return []
        result = e.result
        if result is None:
            return self._hold(e.view, e.start, "cannot plan")
        self.mem.round_moving = e.round_moving
        if not result.ok:
            return self._hold(e.view, e.start, "no path to goal")
        self.mem.took["plan"] = result.elapsed_s
        self.mem.log.info("planned: %s cells, length %.2f cells, smoothed %.2f, %d waypoints, %.1f ms",
                      len(result.cells), result.length, result.smoothed_length,
                      len(result.waypoints), result.elapsed_s * 1e3)
        if e.start == self.mem.goal:
            return self.reached(e.view)
        return self._upload(e.view, result)

    def _upload(self, view: ev.VehicleView, result: PlanResult) -> list:
        origin, blocked = self.mem.position(view), self.world.blocked
        # a vehicle in AUTO swims the new mission's first item from wherever the upload's end finds it
        upload_s = 0.0 if self.mem.stopped else self.mem.took["upload"]
        # the fish is in the first waypoint's cell and swims straight on from where it is, unless
        via_start = (hold_times(result.cells, result.times, result.waypoints[:1])[0] > 0  # it must wait there
                     # the plan's first segment starts at the cell centre; from where the fish really is,
                     # or will be, the straight line to the next waypoint would touch a blocked cell or
                     # another fish's cells
                     or not _clear_to(self.mem, blocked, view, result.waypoints[1], upload_s)
                     or _first_leg_conflict(self.mem, self.fleet, view, result, origin) is not None)
        stop = []
        if via_start and not _clear_to(self.mem, blocked, view, result.waypoints[0], upload_s):
            # nor is the way back through the start cell's centre: it stops before it gets the mission
            stop = [ev.Stop("the way to the new route's first waypoint will not be clear by the upload's end", 0.0)]
        waypoints = result.waypoints if via_start else result.waypoints[1:]
        holds = hold_times(result.cells, result.times, waypoints)
        home = view.state.home
        items = waypoint_items([self.mem.spec.cell_latlon(c) for c in waypoints], (home.lat, home.lon), self.mem.spec.depth_m)
        items = [items[0]] + [_with_hold(it, h) for it, h in zip(items[1:], holds)]
        self.pending = Pending(result, waypoints, via_start, tuple(items))
        self.working = "uploading"
        return stop + [ev.Upload(tuple(items))]

    def watch_upload(self, view: ev.VehicleView) -> list:
        """Stop a moving fish during its upload once the way to the new mission's first item will not be
        clear from where the stop would leave it: a vehicle in AUTO heads there the moment the upload
        ends, before the companion hears of it (an upload that took 11 s on a loaded machine, instead of
        the 0.6 s the route was made for, turned a fish two cells on into a rock)."""
        if self.working != "uploading" or self.mem.stopped or _clear_to(
                self.mem, self.world.blocked, view, self.pending.waypoints[0], self.mem.stop_s()):
            return []
        return self.stop_and_hold(view, "the upload runs long: the way to the new route's first waypoint will "
                                        "not be clear by its end", FishState.HOLDING)

    def on_uploaded(self, e: ev.Uploaded) -> list:
        if self._given_up("started"):
            return []
        up, pending = e.outcome, self.pending
        self.mem.took["upload"] = up.elapsed_s
        if not up.ok:
            self.mem.log.error("upload of %d items failed: %s after %.0f ms", len(pending.items), up.error,
                           up.elapsed_s * 1e3)
            self._retry_soon(e.view, "upload failed")
            return []
        self.mem.log.info("uploaded %d items in %.0f ms (%d retries)", len(pending.items), up.elapsed_s * 1e3, up.retries)
        # a moving fish in AUTO swims the new mission already: it stops now if it must
        held = self._held_back(e.view)
        return held if held is not None else [ev.PrepareStart(arm=self.cfg.companion.arm and not e.view.state.armed)]

    def on_prepared(self, e: ev.StartPrepared) -> list:
        """Armed, item 1 current: the checks of the upload's end once more, right before AUTO sets a stopped
        fish off (on a loaded machine a fish stopped on the first leg in the second between), and the
        route goes out before AUTO, as a hold goes out before the stop: a fish that set off while the fleet
        still saw it hold was run into by one that planned round the hold."""
        self.prepared_s = e.elapsed_s
        if e.error is not None:
            self._retry_soon(e.view, "mission start failed")
            return []
        held = self._held_back(e.view)
        if held is not None:
            return held
        set_auto = e.view.state.custom_mode != MODE_AUTO or self.mem.stopped
        # ArduSub refuses AUTO until its position estimate is ready, for as long as `auto_timeout_s` at the
        # first start: a route published before then could stand for a fish that waits all that time
        self.announced = not set_auto or self.auto_accepted
        actions = self._set_off_now(e.view) if self.announced else []
        return actions + [ev.StartMission(set_auto, e.view.mono_s + self.cfg.companion.auto_timeout_s)]

    def _held_back(self, view: ev.VehicleView) -> list | None:
        """None when the fish may set off on the uploaded route now; else what it does instead."""
        pending = self.pending
        if not _clear_to(self.mem, self.world.blocked, view, pending.waypoints[0], self.mem.took["start"]):
            # the fish swam on during the upload and the new first segment is no longer clear from there,
            # or will not be from where the start finds it: starting the mission would take it through a
            # blocked cell, so it stops and plans from here (on a loaded machine at a high speedup fish
            # set off seconds after planning)
            self.mem.replan.request("moved during the upload", view.mono_s, urgent_at=-math.inf, delay_s=0.0)
            return [ev.Stop("moved during the upload: the way to the first waypoint is no longer clear", 0.0)]
        c = _first_leg_conflict(self.mem, self.fleet, view, pending.result, self.mem.position(view), pending.via_start,
                                new_only=not self.mem.stopped)
        if c is not None:
            # the fleet changed during a slow upload (a fish stopped on the new way, a new plan crosses
            # it): starting would take this fish into it before the next check could stop it. A stopped
            # fish waits anyway, and checks every plan. A moving one set off late only shifts its times
            # into the plans it planned round, which the check after setting off replans for under way;
            # stopping it for those too would keep a fish in a crowd replanning
            self.mem.replan.request(f"after the upload, the first leg runs into {c}", view.mono_s,
                                    urgent_at=-math.inf, delay_s=0.0)
            return [] if self.mem.stopped else [ev.Stop(f"after the upload, the first leg runs into {c}", 0.0)]
        # a fish next to its first leg (`Guard`); a mission back through the start cell's centre turns
        # there, a moment later, for the next waypoint
        legs = pending.waypoints[:2] if pending.via_start else pending.waypoints[:1]
        return self.guard.hold_start(view, [centre(w) for w in legs])

    def on_started(self, e: ev.MissionStarted) -> list:
        self.mem.took["start"] = self.prepared_s + e.elapsed_s
        if e.auto_set:
            self.mem.stopped = False
            self.auto_accepted = True
        view = e.view
        if e.error is not None:  # CommandRejected and CommandTimeout too (logged by `Diagnostics`)
            self._retry_soon(view, "mission start failed")
            # the route went out, and the fish did not set off: the fleet must see it stand again
            return self._still(view, "holding", self.mem.cell(view)) if self.announced and self.mem.stopped else []
        self.mem.set_off_took.append(view.mono_s - self.began)
        # announced: `FishCore`'s schedule check re-times the route if AUTO took long
        actions = [] if self.announced else self._set_off_now(view)
        origin, late = self.set_off
        actions += self.mem.set_state(view, FishState.RUNNING,
                                      f"plan {self.mem.seq}: {len(self.pending.waypoints)} waypoints, {late:+.1f} s off its timing")
        self.replan_if_conflicting(view, f"set off from ({origin[0]:.2f}, {origin[1]:.2f}) {late:+.1f} s off its plan")
        return actions

    def _retry_soon(self, view: ev.VehicleView, why: str) -> None:
        """Plan again in a second, after an upload or a start that failed; at once then if the fish stands."""
        self.mem.replan.request(why, view.mono_s + 1.0, urgent_at=-math.inf if self.mem.stopped else math.inf)

    def _set_off_now(self, view: ev.VehicleView) -> list:
        """Adopt and publish the uploaded route as swum from where the fish is, from now."""
        origin = self.mem.position(view)
        result, swum, late = _set_off(view, self.pending, origin, self.mem.sec_per_cell)
        self.set_off = (origin, late)
        return self._adopt(view, result, swum, self.pending.items)

    def on_stopped(self, e: ev.Stopped) -> list:
        why, observe_s = e.action.why, e.action.observe_s
        self.mem.stops_took.append(e.elapsed_s)
        if e.error is not None:
            if observe_s is None:
                self.mem.log.error("could not switch to POSHOLD: %s", e.error)
            else:
                self.mem.log.error("could not stop (%s): %s", why, e.error)
            return []
        self.mem.stopped = True
        if observe_s is not None:
            self.mem.observe_until = e.view.fleet_s + observe_s
            self.mem.log.warning("stopped: %s; watching %.1f s before the replan", why, observe_s)
        plan = self.mem.plan
        if plan is not None and plan.moving and self.mem.state == FishState.RUNNING:
            # stopped under way (an obstacle or a stopped fish ahead, a first leg that runs into the
            # fleet): the fleet must see it stand, not a moving plan re-timed on and on while it waits
            return self._still(e.view, "holding", self.mem.cell(e.view)) + self.mem.set_state(
                e.view, FishState.HOLDING, f"stopped: {why}")
        if plan is None or plan.moving:
            return []
        # the cells held were where the fish was when it decided to stop and those it could coast
        # through; on a slow link the mode change takes a second or more: hold where it really is,
        # whether it stopped farther on or short of the cells ahead it held
        near, held = set(cells_near(self.mem.position(e.view), TRACK_HALFWIDTH_CELLS)), set(plan.cells)
        if near <= held and held <= near | {plan.cells[-1]}:
            return []
        here = self.mem.cell(e.view)
        self.mem.log.info("stopped %s the cells it held: holding at %s", "within" if near <= held else "past",
                          list(here))
        return self._still(e.view, plan.status, here)

    def resume(self, view: ev.VehicleView, items: list[MissionItem]) -> list:
        """After a companion restart: adopt the mission the vehicle is swimming, if it still leads to the goal.

        The vehicle is armed in AUTO with a mission whose last waypoint is this
        fish's goal and whose remaining segments are clear on the map: the agent
        publishes that route as its plan (seq above the last one on the bus) and
        uploads nothing. Otherwise (no actions) it plans afresh.
        """
        current = view.state.mission_current if view.state.mission_current is not None else 1
        route = _resumed_route(self.mem, self.world.blocked, view, items[max(current, 1):])
        if len(items) < 2 or route is None:
            return []
        result = PlanResult("ok", route, path_length(route), route, path_length(route), -1, [], 0.0, None,
                            {"algorithm": "resumed"}, [])
        self.mem.planned_round = None  # not known: fish it runs into give way as if it could not
        first, last = waypoint_times([], [], route, view.fleet_s, self.mem.sec_per_cell)
        swum = stops(route, first, last, origin=self.mem.position(view))
        actions = self._adopt(view, result, swum, items)
        return actions + self.mem.set_state(view, FishState.RUNNING,
                                         f"resumed the vehicle's mission at item {current} of {len(items) - 1}, "
                                         f"plan {self.mem.seq}, nothing uploaded")

    def _adopt(self, view: ev.VehicleView, result: PlanResult, swum, items) -> list:
        """Make ``result``, swum along the stops ``swum`` as the mission ``items``, the fish's route and publish it."""
        # the published track is swept from the quantized stops, as every receiver of the compact form sweeps it
        stamp, stops = compact.quantize(view.fleet_s, swum)
        plan = bus.route_plan(self.cfg.fleet, self.mem.fish.id, self.mem.next_seq(), stamp, result, self.mem.goal,
                              self.mem.spec, stops, self.mem.replans, self.mem.planned_round)
        self.mem.route = Route(plan, list(plan.cells), Schedule(list(stops)), len(items) - 1,
                               self.mem.mission_points(items))
        return [self.mem.publish(view, plan)]

    def replan_if_conflicting(self, view: ev.VehicleView, why: str) -> None:
        """After this fish published a plan re-timed, or set off from where it really is: replan if that
        conflicts with what binds it (`FleetState.binding`) beyond the cells it stands in (a replan
        from here cannot avoid those: replanning for them only made it replan again and again, while
        the fish whose plan it runs into sees this one's cells committed and gives way)."""
        ahead = self.mem.beyond_here(view, self.mem.plan)
        c = self.fleet.first_binding_conflict(self.mem.fish.id, ahead, self.mem.commit_until(view.fleet_s),
                                              check_margin(self.mem.margin_s), view.mono_s)
        if c is not None:
            other = self.fleet.latest_plan(c.other)
            self.mem.replan_for_conflict(view, f"{why}: {c}", c, other is not None and other.moving)

    def _still(self, view: ev.VehicleView, status: str, cell: Cell, coast: bool = False) -> list:
        """Publish a plan that holds ``cell`` and every cell within `TRACK_HALFWIDTH_CELLS` of where the
        fish is, for good (a fish stops anywhere in its cell); ``coast``: it is being stopped, and the
        cells it swims on its track until the stop takes effect too."""
        held = self.mem.cells_here(view) | (self.mem.coasting(view) if coast else set())
        stamp = compact.quantized_stamp(view.fleet_s)
        plan = bus.still_plan(self.cfg.fleet, self.mem.fish.id, self.mem.next_seq(), stamp, status, cell, held,
                              self.mem.goal, self.mem.spec, self.mem.replans)
        self.mem.route = Route(plan, [], None, 0)
        return [self.mem.publish(view, plan)]

    # The hold goes out before the stop: the mode change may take seconds on a slow link, and the
    # fleet must know meanwhile where the fish may come to rest; the hold again where it did follows it.

    def _hold(self, view: ev.VehicleView, cell: Cell, why: str) -> list:
        return self._still(view, "no_path", cell, coast=True) + [ev.Stop(why, None)] + self.mem.set_state(
            view, FishState.HOLDING, f"{why}: holding at {list(cell)}, status no_path")

    def stop_and_hold(self, view: ev.VehicleView, why: str, state: FishState) -> list:
        """Publish a plan that holds the cells where the fish is and those it swims until it stops
        (status "holding"), and stop (POSHOLD)."""
        return self._still(view, "holding", self.mem.cell(view), coast=True) + [ev.Stop(why, None)] + \
            self.mem.set_state(view, state, why)

    def reached(self, view: ev.VehicleView) -> list:
        return self._still(view, "reached", self.mem.goal) + self.mem.set_state(
            view, FishState.REACHED, f"reached goal {list(self.mem.goal)}")


def _set_off(view: ev.VehicleView, pending: Pending, origin: Point, sec_per_cell: float):
    """The route a fish that set off from ``origin`` now swims (the plan's, or the part still ahead), its
    stops timed as it will swim them, and how late it set off (fleet s) against the plan's timing."""
    result = pending.result
    now = view.fleet_s
    first, last = waypoint_times(result.cells, result.times, result.waypoints, now, sec_per_cell)
    ahead = _heading_to(view, result.waypoints, origin, pending.via_start)
    if ahead is None:
        # the route was timed from when the fish was expected to set off; it sets off now, after
        # the upload (seconds of fleet time at a speedup), sooner or later: publish when it will
        # really be where
        late = now - first[result.waypoints[0]]
        return result, [(p, arr + late, dep + late) for p, arr, dep in stops(result.waypoints, first, last, origin,
                                                                             pending.via_start)], late
    # the vehicle started the mission before its acknowledgement came (a slow link) and has
    # passed waypoints since: the track goes on from where it is, not back to the first, and
    # the plan's waypoints are the fish's cell and those still ahead (as its stops, which
    # the compact form carries)
    planned = stops(result.waypoints, first, last)
    i = ahead
    # there from here at the fish's speed: its time on the segment, or the way back to the
    # waypoint the vehicle still swims to when it is past it
    late = now + math.dist(origin, planned[i][0]) * sec_per_cell - planned[i][1]
    swum = [(origin, now, now)] + [(p, a + late, d + late) for p, a, d in planned[i:]]
    return dataclasses.replace(result, waypoints=[cell_of(origin)] + list(result.waypoints[i:])), swum, late


def _first_leg_conflict(mem: FishMemory, fleet: FleetState, view: ev.VehicleView, result: PlanResult, origin: Point,
                        via_start: bool = False, new_only: bool = False):
    """The conflict, if any, of the way from ``origin`` to the second waypoint (through the first one's
    centre with ``via_start``) with the plans this fish respects now (the planner kept clear the
    line from the start cell's centre, round the plans it was given); ``new_only``: with those
    that came since it planned."""
    first, last = waypoint_times(result.cells, result.times, result.waypoints, view.fleet_s, mem.sec_per_cell)
    # from now, once the route's planned start is past (as `_set_off` publishes it): after an upload of
    # seconds a leg checked at its planned times went by before a fish stopped on it, and passed
    late = max(view.fleet_s - first[result.waypoints[0]], 0.0)
    first, last = ({c: t + late for c, t in d.items()} for d in (first, last))
    cells, times = timed_track(stops(result.waypoints, first, last, origin, via_start))
    # a conflict in the cells the fish stands in is there whether it starts or not (the other fish
    # plans round its hold): counting it would only make it replan into the same one again
    mine = mem.beyond_here(view, bus.Plan(mem.fleet_name, mem.fish.id, 0, view.fleet_s, bus.MOVING, cells[0], mem.goal,
                                          tuple(cells), tuple(times)))
    arrive = first[result.waypoints[1]]
    respected = fleet.plans_to_respect(mem.fish.id, view.mono_s, commit_until=mem.commit_until(view.fleet_s))
    known = mem.planned_round or {}
    for other in respected:
        if new_only and known.get(str(other.fish)) == other.seq:
            continue
        c = first_conflict(mine, other, check_margin(mem.margin_s))
        if c is not None and c.t <= arrive:
            return c
    return None


def _resumed_route(mem: FishMemory, blocked, view: ev.VehicleView, ahead: list[MissionItem]) -> list[Cell] | None:
    """The route of the mission items still ``ahead`` of the vehicle, from its cell; None unless it ends at
    the goal and every segment of it is clear on the map."""
    cells = [mem.spec.latlon_to_cell(it.lat, it.lon) for it in ahead]
    if not cells or cells[-1] != mem.goal:
        return None
    here = mem.cell(view)
    route = [here] + [c for c in cells if c != here]
    if not clear_line(blocked, mem.position(view), route[min(1, len(route) - 1)]) or any(
            not clear_line(blocked, centre(a), b) for a, b in zip(route[1:], route[2:])):
        return None
    return route


def _heading_to(view: ev.VehicleView, waypoints: list[Cell], origin: Point, via_start: bool) -> int | None:
    """The waypoint a fish that has already passed its second one swims to (`along_route`, on the
    segments up to the vehicle's current mission item); None for a fish that has not."""
    current = view.state.mission_current
    if current is None:
        return None
    # the vehicle swims to its current item: the fish is on a segment up to that one (which item
    # is the first waypoint's depends on whether the mission goes through it)
    i = along_route(waypoints, origin, upto=current - (1 if via_start else 0))
    return None if i < 2 else i


def _clear_to(mem: FishMemory, blocked, view: ev.VehicleView, waypoint: Cell, within_s: float) -> bool:
    """Whether the line to ``waypoint`` is clear from where the fish is, and from where it will be in
    ``within_s`` wall seconds (a mission start or an upload: under load most of a second or more)."""
    here, pos = mem.position(view), view.state.position
    ahead = within_s * view.clock_rate / mem.spec.cell_m  # cells swum meanwhile per m/s
    return _clear_from(blocked, here, (here[0] - pos.vn_mps * ahead, here[1] + pos.ve_mps * ahead), waypoint)


def _clear_from(blocked, here: Point, there: Point, waypoint: Cell) -> bool:
    """Whether the lines to ``waypoint`` from ``here`` and from ``there``, where the fish swims on to, are
    clear, and ``there`` is not in a blocked cell of the grid (outside it is open water)."""
    into = cell_of(there)
    inside = 0 <= into[0] < blocked.shape[0] and 0 <= into[1] < blocked.shape[1]
    return clear_line(blocked, here, waypoint) and clear_line(blocked, there, waypoint) and (
        into == cell_of(here) or not inside or not blocked[into])


def _with_hold(item: MissionItem, hold_s: float) -> MissionItem:
    """MAV_CMD_NAV_WAYPOINT param1 is the hold time at the waypoint (s)."""
    return item if hold_s <= 0 else MissionItem(**{**vars(item), "param1": float(round(hold_s, 2))})
