"""What the map and the fleet say about a fish's way ahead: replan, or stop first.

New obstacles near the path make the fish replan; one close ahead in front of
it stops it first (POSHOLD), unless it is moving towards the fish, which then
gets out of its way at once. Moving obstacles' predicted ways are checked
against the plan ahead. Another fish's plan that binds this one and runs into
it makes it replan; a fish that stopped or arrived right on its way stops it.
Every reaction is a replan request (`ReplanScheduler`) and, to stop, a `Stop`
action; the rules' thresholds are named here.
"""

from __future__ import annotations

import itertools
import math

from companion import bus
from companion.agent import events as ev
from companion.agent.memory import FishMemory, FishState
from companion.config import FleetConfig
from companion.conflict import first_conflict
from companion.fleet import FleetState, check_margin
from companion.grid import Cell, centre
from companion.world import BadScan, Change, SkippedScan, WorldView, deskew

# The track ahead this far (cell centres within this many cells of the fish, up to the first farther
# one) is close: an obstacle next to it there may step onto it. Counted in distance, not track cells:
# a published track also lists the band cells either side, and round where the fish set off.
CLOSE_AHEAD_CELLS = 6
# An obstacle found this close (cell centre to fish, in cells) in front of the fish stops the fish
# (POSHOLD) at once, before the replan: at 0.8 m/s the fish would be in it before a new mission
# reached the vehicle (a fish that turns at a waypoint may see a cell next to it only then).
STOP_DISTANCE_CELLS = 2.0
# A stopped fish watches this long (fleet seconds) before it replans: the sonar needs a few pings
# to tell a moving obstacle (cells that clear behind it) from a still one and to fit its velocity;
# replanning at once plans round a shuttle as if it stood still.
STOP_OBSERVE_S = 1.5
# A fish whose plan runs into a fish that stopped (no path) or arrived, within this many cells of
# travel, stops at once too: at speedup 2 it swims half a metre while its replan is uploaded.
STOP_CONFLICT_CELLS = 2.0
IN_THE_WAY_CELLS = 2  # the fish's cell and the first cells of its track ahead that count as its place
# A fish swimming towards another that holds within this many cells of it, on a line that passes
# closer than `COURSE_MISS_CELLS` to it, is on course to hit it (two fish closer than half a cell touch).
CLOSING_CELLS = 1.5
COURSE_MISS_CELLS = 0.75
# A ping read more than this long (monotonic s) after it arrived was read late: the fish it saw may
# have swum on since.
LATE_PING_S = 0.5
FLEET_CHECK_S = 2.0  # monotonic s between checks of this fish's plan against the fleet's latest plans
MOVING_CHECK_S = 1.0  # fleet s between checks of the plan ahead against the moving obstacles' predictions


class Hazards:
    """One fish's reactions to its sonar, other fish's reports and other fish's plans."""

    def __init__(self, cfg: FleetConfig, mem: FishMemory, world: WorldView, fleet: FleetState):
        self.cfg, self.mem, self.world, self.fleet = cfg, mem, world, fleet
        # (own plan's seq, {(id, slack): (another fish's plan, whether the two keep clear)}) (`_keeps_clear`)
        self._clear_of: tuple[int | None, dict] = (None, {})
        self.goal_doubted = False  # `doubt_goal`

    def on_sonar(self, e: ev.SonarReadings) -> list:
        # the other fish's echoes are fish, not obstacles: round where they are, or where they have
        # been of late for a ping read late (`companion.fleet.TRAIL_S`)
        ignore = {late: self.fleet.around_others(self.mem.fish.id, late) for late in (False, True)}
        total = Change()
        for reading in e.readings:
            if reading.position is not None and not self.mem.position_check.believes(reading.position, e.view.clock_rate):
                self.mem.sonar_skipped += 1  # taken at a position that jumped (`companion.agent.glitch`)
                continue
            try:
                scan, n, east = deskew(reading, self.mem.spec, e.view.clock_rate)
            except BadScan as exc:
                self.mem.sonar_rejected += 1
                self.mem.log.debug("sonar message rejected: %s", exc)
                continue
            except SkippedScan:
                self.mem.sonar_skipped += 1  # before the first pose, or turning too fast: not bad input
                continue
            late = e.view.mono_s - reading.time_s > LATE_PING_S
            ch = self.world.integrate(scan, n, east, ignore[late], now=e.view.fleet_s)
            total.blocked |= ch.blocked
            total.cleared |= ch.cleared
        if not total:
            return []
        actions = self.on_map_change(e.view, total, source="sonar")
        return actions + [ev.PublishObstacles(frozenset(total.blocked), frozenset(total.cleared))]

    def on_obstacles_heard(self, e: ev.ObstaclesHeard) -> list:
        # the reporter left out the cells round every fish it knew of; filtering its report by
        # the fish round here again would drop the very obstacle it stopped next to
        report = e.report
        ch = self.world.add_reported(report["cells"], {self.mem.cell(e.view)}, now=e.view.fleet_s,
                                     cleared=report.get("cleared", ()))
        return self.on_map_change(e.view, ch, source=f"fish {report['fish']}") if ch else []

    def on_pose_heard(self, e: ev.PoseHeard) -> list:
        """Where another fish is, there is no obstacle (`WorldView.water_at`)."""
        if e.view.fleet_s is None:
            return []
        ch = self.world.water_at((e.pose["row"], e.pose["col"]), now=e.view.fleet_s)
        return self.on_map_change(e.view, ch, source=f"fish {e.pose['fish']} is there") if ch else []

    def on_map_change(self, view: ev.VehicleView, change: Change, source: str) -> list:
        """Replan for new obstacles near the path; stop first for one close ahead."""
        if change.blocked:
            self.mem.log.info("%s: obstacle cells added %s", source, sorted(map(list, change.blocked)))
        if change.cleared:
            self.mem.log.info("%s: cells cleared %s", source, sorted(map(list, change.cleared)))
        now = view.mono_s
        if self.mem.state == FishState.HOLDING:
            self.mem.replan.request("map changed", now)  # the fish is still: the rate limit may pace these
            return []
        hit = self._hit_ahead(view, change.blocked)
        if not hit:
            crossing = self._moving_crossing(view) if change.blocked else None
            if crossing is not None:
                self.mem.replan.request(f"moving obstacle across the path at {list(crossing)}", now, urgent_at=-math.inf)
            return []
        reason = f"obstacle at {sorted(map(list, hit))[0]} near the path"
        nearest = self._nearest_in_front(view, change.blocked)
        if self.mem.state != FishState.RUNNING or nearest is None or \
                math.dist(centre(nearest), self.mem.position(view)) > STOP_DISTANCE_CELLS:
            self.mem.replan.request(reason, now, urgent_at=-math.inf)
            return []
        self.mem.replan.request(reason, now, urgent_at=-math.inf, delay_s=0.0)
        if self._in_the_way(view) or self.world.moved_in(nearest):
            # it is coming (predicted here) or it just moved into water the sonar saw free:
            # stopping here would wait for it; get out of its way instead, at once
            self.mem.log.warning("moving obstacle heading for the fish at %s: replanning at once", list(self.mem.cell(view)))
            return []
        return [ev.Stop(f"obstacle at {list(nearest)} close ahead", STOP_OBSERVE_S)]

    def _hit_ahead(self, view: ev.VehicleView, blocked: set[Cell]) -> set[Cell]:
        """The track cells ahead near new obstacles: within ``obstacle_near_path_cells``, and close
        ahead (`CLOSE_AHEAD_CELLS`) also next to one, which may be moving and step onto it."""
        n = self.cfg.companion.obstacle_near_path_cells
        near = {(r + dr, c + dc) for r, c in blocked for dr in range(-n, n + 1) for dc in range(-n, n + 1)}
        ahead = self.mem.remaining_track(view)
        hit = near.intersection(ahead)
        if ahead:
            here = self.mem.position(view)
            close = {(r + dr, c + dc) for r, c in blocked for dr in (-1, 0, 1) for dc in (-1, 0, 1)}
            hit |= close.intersection(itertools.takewhile(
                lambda c: math.dist(centre(c), here) <= CLOSE_AHEAD_CELLS, ahead))
        return hit

    def _nearest_in_front(self, view: ev.VehicleView, blocked: set[Cell]) -> Cell | None:
        """The nearest new obstacle in front of the fish: on its side of the line through it, square to
        its way along the track (one beside the track may step onto it; one behind is no danger)."""
        ahead = self.mem.remaining_track(view)
        rc = self.mem.position(view)
        nxt = ahead[min(2, len(ahead) - 1)] if ahead else self.mem.cell(view)
        way = (nxt[0] + 0.5 - rc[0], nxt[1] + 0.5 - rc[1])
        in_front = [c for c in blocked if (c[0] + 0.5 - rc[0]) * way[0] + (c[1] + 0.5 - rc[1]) * way[1] > 0.0]
        return min(in_front, key=lambda c: math.dist(centre(c), rc), default=None)

    def _in_the_way(self, view: ev.VehicleView) -> bool:
        """Whether a moving obstacle is coming for the fish's cell or the next cells of its track (a fish
        that stops now brakes into the next one)."""
        return self.world.in_the_way(view.fleet_s, {self.mem.cell(view), *self.mem.remaining_track(view)[:IN_THE_WAY_CELLS]})

    def _moving_crossing(self, view: ev.VehicleView) -> Cell | None:
        if self.mem.plan is None or self.mem.state != FishState.RUNNING:
            return None
        rest = self.mem.remaining_plan(view.fleet_s)
        return self.world.crossing(view.fleet_s, rest.cells, rest.times)

    def check_moving(self, view: ev.VehicleView) -> None:
        """Every `MOVING_CHECK_S`: replan when a moving obstacle's prediction now crosses the plan ahead.

        Its reach widens while it is out of sight, and a new sighting moves it;
        a plan made when the planner had to drop the moving obstacles (no way
        round them) is left alone until the map changes.
        """
        t = view.fleet_s
        if t - self.mem.last["moving"] < MOVING_CHECK_S or self.mem.replan.due is not None or not self.mem.round_moving:
            return
        self.mem.last["moving"] = t
        crossing = self._moving_crossing(view)
        if crossing is not None:
            self.mem.replan.request(f"moving obstacle across the path at {list(crossing)}", view.mono_s,
                                urgent_at=-math.inf, delay_s=0.0)

    def doubt_goal(self, view: ev.VehicleView) -> None:
        """Before a replan: a goal the chart leaves free but echoes blocked (another fish's report, a
        ping of a fish that has left) is taken for water once, so the fish does not hold for good two
        cells from its goal: swimming up to it, its own sonar finds a rock really there again, and the
        fish stops (`STOP_DISTANCE_CELLS`) and holds."""
        goal = self.mem.goal
        if self.goal_doubted or not self.world.blocked[goal] or self.world.chart[goal]:
            return
        self.goal_doubted = True
        self.mem.log.warning("goal %s is blocked by echoes only, not on the chart: planning to it, once", list(goal))
        self.world.water_at(goal, now=view.fleet_s)

    def on_plan_heard(self, e: ev.PlanHeard) -> list:
        other = e.plan
        if e.fresh:
            self.mem.heard(other, e.view.fleet_s)
        if self.mem.plan is not None and self.mem.state == FishState.RUNNING:
            return self._check_conflict(e.view, other)
        if self.mem.state == FishState.HOLDING and self.fleet.may_open_the_way(self.mem.fish.id, other):
            # a fish we planned around moved on or arrived: the way may be open now
            self.mem.replan.request(f"fish {other.fish} {other.status} plan {other.seq}", e.view.mono_s)
        return []

    def recheck_fleet(self, view: ev.VehicleView) -> list:
        """The fleet's latest plans against this fish's again (every `FLEET_CHECK_S`), as if each had just
        been heard: what binds a fish changes with the time too (another fish's committed cells move on
        with it, `FleetState.binding`), and a holding fish's way opens as the fish it planned round move
        on. The first plan that calls for a stop ends the round."""
        return self._recheck(view, self.fleet.latest_plans(exclude=self.mem.fish.id))

    def recheck_still(self, view: ev.VehicleView) -> list:
        """The plans of the fish that stand still against this fish's, at every tick while its replan is
        under way: the route it swims meanwhile may run into one of them sooner than the replan ends
        (an upload that took 0.1 s last time can take 6 s on a loaded link), and the fleet check every
        `FLEET_CHECK_S` then stops it up to that much later than `react_to` would."""
        if self.mem.plan is None or self.mem.state != FishState.RUNNING:
            return []
        return self._recheck(view, [p for p in self.fleet.latest_plans(exclude=self.mem.fish.id) if not p.moving])

    def _recheck(self, view: ev.VehicleView, plans) -> list:
        """Each of ``plans`` as if just heard, until one calls for a stop: its actions."""
        for other in plans:
            actions = self.on_plan_heard(ev.PlanHeard(view, other))
            if actions:
                return actions
        return []

    def _check_conflict(self, view: ev.VehicleView, other: bus.Plan) -> list:
        # against that fish's latest plan: one that replans every few tenths of a second must not have
        # each of its plans skipped because the next is in by the time this one is read
        latest = self.fleet.latest_plan(other.fish)
        other = latest if latest is not None and latest.seq > other.seq else other
        if self._keeps_clear(view, other):
            return []
        bound = self.fleet.binding(self.mem.fish.id, self.mem.plan, other, self.mem.commit_until(view.fleet_s), view.mono_s)
        return [] if bound is None else self.react_to(view, bound)

    def _keeps_clear(self, view: ev.VehicleView, other: bus.Plan) -> bool:
        """Whether all of this fish's plan keeps clear of all of ``other``, and so every part of it of every
        part that binds it: worked out once per pair of plans, not at every fleet check."""
        full = self.fleet.respected(self.mem.fish.id, other, view.mono_s, commit_until=math.inf)
        if full is None:
            return False
        own = self.mem.plan.seq
        if self._clear_of[0] != own:
            self._clear_of = (own, {})
        # by the plan itself (kept, so that its id is not another's): a fish not heard holds a plan of
        # the same seq as its last one (`companion.busloss`)
        key = (id(other), full.slack_s)
        known = self._clear_of[1].get(key)
        if known is None or known[0] is not other:
            known = self._clear_of[1][key] = (
                other, first_conflict(self.mem.plan, full, check_margin(self.mem.margin_s)) is None)
        return known[1]

    def _on_course_to(self, view: ev.VehicleView, other: int) -> bool:
        """Whether this fish swims towards fish ``other`` (its last pose), within `CLOSING_CELLS` of it, on
        a line that passes closer than `COURSE_MISS_CELLS`: a fish that reads another's hold a moment late
        is in its cells already, and only stopping keeps it off."""
        pose = self.fleet.latest_pose(other)
        p = view.state.position
        if pose is None or p is None:
            return False
        spec = self.mem.spec
        there = spec.ne_to_rc(*spec.latlon_to_ne(pose["lat"], pose["lon"]))
        here = self.mem.position(view)
        dr, dc = there[0] - here[0], there[1] - here[1]
        vr, vc = -p.vn_mps, p.ve_mps  # rows count southwards
        speed = math.hypot(vr, vc)
        if speed < 0.05 or math.hypot(dr, dc) > CLOSING_CELLS or dr * vr + dc * vc <= 0:
            return False
        return abs(dr * vc - dc * vr) / speed < COURSE_MISS_CELLS

    def react_to(self, view: ev.VehicleView, bound: bus.Plan) -> list:
        """Replan when the plan ahead runs into ``bound`` (what of another fish's plan binds this one);
        stop first when that fish is still right on its way."""
        if self.mem.plan is None or self.mem.state != FishState.RUNNING:
            return []
        rest = self.mem.remaining_plan(view.fleet_s)
        # a still fish's hold over the cells this one stands in is there whether it stops or not: only
        # swimming on gets it out (two fish at rest in one cell that stop for each other's holds replan,
        # set off and stop again, a few times a second); unless it swims on into that fish
        whole = bound.moving or self._on_course_to(view, bound.fish)
        c = first_conflict(rest if whole else self.mem.beyond_here(view, rest), bound, check_margin(self.mem.margin_s))
        if c is None:
            return []
        ahead_s = c.t - view.fleet_s
        # a fish that stopped (no path) or arrived right on this fish's way, or any fish's plan
        # sooner than this fish could swim a new course: swimming on while the replan is made and
        # uploaded would take it into that fish
        reach_s = self.mem.course_change_s(view.clock_rate) + self.mem.sec_per_cell
        if ahead_s > reach_s and (bound.moving or ahead_s > STOP_CONFLICT_CELLS * self.mem.sec_per_cell):
            self.mem.replan_for_conflict(view, str(c), c, bound.moving)
            return []
        self.mem.replan.request(str(c), view.mono_s, urgent_at=-math.inf, delay_s=0.0)
        return [ev.Stop(f"fish {bound.fish} {bound.status} at {list(c.cell)}, {max(ahead_s, 0.0):.1f} s ahead", 0.0)]
