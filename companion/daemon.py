"""The companion daemon: one `FishAgent` per fish ties link, world view, planner and bus together.

Data flow, per fish (one thread each)::

    VehicleLink (MAVLink in) --pose, OBSTACLE_DISTANCE--> WorldView --grid--> plan_path
        --> mission items --> VehicleLink.upload_mission (MAVLink out)
        --> plan payload --> Bus (Zenoh out) --> other fish's FleetState

A dispatcher thread drains the bus inbox into the shared `FleetState` and
hands other fish's obstacle reports and conflicting plans to the agents.

Agent states: CONNECTING -> WAITING_POSITION -> (the first plans of the fish that
outrank it, at most `START_WAIT_S`; then plan) -> RUNNING <-> replan
-> REACHED; HOLDING when there is no path (replans when the map changes);
LOST while the vehicle is silent (resynchronises when it is back).
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import logging
import math
import queue
import signal
import sys
import threading
import time
from collections import deque

import numpy as np

from companion import bus as busmod
from companion.config import ConfigError, FishConfig, FleetConfig, load_fleet
from companion.fleet import MOVING, FleetState, first_conflict, outranks, reservations_for
from companion.grid import Cell, load_map, path_length, ray_cells
from companion.mavlink import MODE_AUTO, MODE_POSHOLD
from companion.mavlink.link import LinkError, VehicleLink
from companion.mavlink.mission import MissionDownloadError, MissionItem, waypoint_items
from companion.planner import PlanResult, plan_path
from companion.schedule import Point, Schedule
from companion.world import BadScan, Change, Scan, WorldView

log = logging.getLogger("shoal.companion")
Stop = tuple[Point, float, float]  # a point the fish swims through (row, col), its arrival and departure

TICK_S = 0.05
POSE_PERIOD_S = 0.5
PLAN_REPEAT_S = 2.0
STATUS_PERIOD_S = 5.0
REACHED_RADIUS_CELLS = 0.5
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
# Moving obstacles are planned round with a berth of a cell and their speed known to 50 %
# (`WorldView.predicted_reservations`); where that seals the way, with only the cells they are
# predicted in and their speed known to this share.
TIGHT_SPEED_ERROR = 0.25
TIGHT_PAD_CELLS = 0.25
# A fish whose cell a moving obstacle is predicted in this soon (fleet s) does not stop for it
# (it would wait to be hit): it replans at once, out of the obstacle's way.
GET_AWAY_S = 6.0
IN_THE_WAY_CELLS = 2  # the fish's cell and the first cells of its track ahead that count as its place
# Every fish plans round the next this many cells of travel of every other fish, whatever their
# priorities (`FleetState.respected`): a fish cannot get out of the way sooner than it can replan,
# upload and turn.
COMMIT_CELLS = 2.0
MOVING_CHECK_S = 1.0  # fleet s between checks of the plan ahead against the moving obstacles' predictions
AGENT_RESTART_S = 2.0
# The first plan waits for the plans of the fish that outrank this one (`FleetState.waiting_for`),
# at most this long (wall seconds): a fish that is offline does not keep the fleet in port.
START_WAIT_S = 15.0
RESUME_DOWNLOAD_S = 10.0
SONAR_MAX_YAW_RATE_DPS = 45.0  # pings taken while turning faster are not mapped
# Published tracks cover a band this wide either side of each segment: a fish tracks its line to
# about 0.15 cells, so another fish outside the band's cells is at least half a cell away.
TRACK_HALFWIDTH_CELLS = 0.35
RECENT_OBSTACLE_S = 10.0  # fleet-clock seconds a newly seen obstacle keeps a one-cell berth
# Plans are made with the full safety margin but a published plan is only replanned when another
# comes closer than this share of it: a fish that sets off 0.2 s late, or a neighbour re-timed by a
# second, must not start a fleet-wide cascade of replans (which then hits the rate limit and
# defers the replans that matter).
CONFLICT_TOLERANCE = 0.6
# A fish more than this share of the safety margin late or early (measured on its waypoint
# schedule) republishes its plan re-timed: with every fish within it of its published plan, plans
# that keep CONFLICT_TOLERANCE of the margin apart keep the fish 0.6 - 2/6 = 0.27 margins apart
# (0.8 s, 0.64 m at 0.8 m/s, for the default 3 s).
RETIME_SHARE = 1 / 6
RETIME_MIN_S = 0.1
IMMINENT_CONFLICT_S = 20.0  # fleet seconds: a conflict closer than this is replanned whatever the rate
URGENT_REPLAN_FACTOR = 2  # even urgent replans wait beyond this many times max_replans_per_min (a loop)
MODE_RETRY_S = 60.0

CONNECTING = "connecting"
WAITING_POSITION = "waiting_position"
RUNNING = "running"
HOLDING = "holding"
REACHED = "reached"
LOST = "lost"


class FishLog(logging.LoggerAdapter):
    def process(self, msg, kwargs):
        return f"fish {self.extra['fish']}: {msg}", kwargs


class FishAgent:
    """Everything the companion knows and does for one fish."""

    def __init__(self, cfg: FleetConfig, fish: FishConfig, chart: np.ndarray | None,
                 fleet: FleetState, bus: busmod.Bus | None):
        self.cfg, self.fish, self.fleet, self.bus = cfg, fish, fleet, bus
        self.spec = cfg.grid
        self.log = FishLog(log, {"fish": fish.id})
        self.world = WorldView(self.spec, chart)
        self.link: VehicleLink | None = None
        self.goal: Cell = fish.goal
        self.state = CONNECTING
        # plan seq starts at the UNIX time in ms, so it rises across companion restarts too
        # (other fish drop a plan whose seq is not above the one they hold)
        self.seq = int(time.time() * 1000)
        self.plan: dict | None = None
        self.track: list[Cell] = []  # cells the current mission sweeps (supercover of its segments)
        self.schedule: Schedule | None = None  # when the fish should be at each waypoint of its mission
        self.events: queue.Queue = queue.Queue()  # (kind, payload) from the dispatcher
        self.replan_due: float | None = None
        self.replan_reason = ""
        # fleet time from which the pending replan is exempt from the rate limit (-inf: at once,
        # inf: never); the most urgent trigger of those joined in the debounce window wins
        self.replan_urgent_at = math.inf
        self.replans = 0
        self.recent_replans: deque[float] = deque()
        self.sec_per_cell = self.spec.cell_m / fish.speed_mps
        self._last_pose = 0.0
        self._last_plan_put = 0.0
        self._last_status = 0.0
        self.detail = ""
        self.sonar_rejected = 0
        self.sonar_skipped = 0
        self.mission_last_seq = 0
        self._before_lost = CONNECTING
        self.stopped = False  # put in POSHOLD by the companion (its heartbeat may not say so yet)
        self.start_by: float | None = None  # waiting to plan the first route until then at most
        self.observe_until = 0.0  # fleet time: a stopped fish replans only after watching until then
        self.planned_round_moving = True  # the plan keeps out of moving obstacles' predicted cells
        self.planned_round: dict[str, int] | None = None  # the plans (fish -> seq) the current route keeps clear of
        self._last_moving_check = 0.0  # fleet time

    # ---- the loop ----------------------------------------------------------

    def run(self, stop: threading.Event) -> None:
        """Serve the fish until ``stop``; a failure is logged and the agent starts over on a new link."""
        while not stop.is_set():
            try:
                if self._connect(stop):
                    self._loop(stop)
            except Exception:  # the agent of one fish must not take the others down
                self.log.exception("agent failed; restarting it in %.0f s", AGENT_RESTART_S)
                stop.wait(AGENT_RESTART_S)
            finally:
                if self.link is not None:
                    self.link.close()
                    self.link = None

    def _connect(self, stop: threading.Event) -> bool:
        """Open the link and wait for heartbeat, a valid position, home and the fleet clock."""
        self.log.info("connecting to %s", self.fish.connection)
        while self.link is None and not stop.is_set():
            try:
                self.link = VehicleLink(self.fish.connection, self.fish.id, signing_key=self.fish.signing_key)
            except LinkError as exc:
                self.log.warning("%s; retrying", exc)
                stop.wait(2.0)
        if not self._wait(stop, self.link.wait_heartbeat):
            return False
        self.log.info("connected: heartbeat from sysid %d", self.fish.id)
        self._set_state(WAITING_POSITION, "waiting for a valid position and home")
        if not self._wait(stop, self.link.wait_position):
            return False
        while self.link.fleet_time() is None or self.link.state.position is None:
            if stop.wait(0.1):  # a valid LOCAL_POSITION_NED may come before GLOBAL_POSITION_INT
                return False
        self.log.info("position valid at cell %s", list(self.cell()))
        return True

    def _resume(self) -> bool:
        """After a companion restart: adopt the mission the vehicle is swimming, if it still leads to the goal.

        The vehicle is armed in AUTO with a mission whose last waypoint is this
        fish's goal and whose remaining segments are clear on the map: the agent
        publishes that route as its plan (seq above the last one on the bus) and
        uploads nothing. Otherwise it plans afresh.
        """
        st = self.link.state
        own = self.fleet.latest_plan(self.fish.id)
        self.seq = max(self.seq, own["seq"] if own else 0)
        if not (st.armed and st.custom_mode == MODE_AUTO):
            return False
        try:
            items = self.link.download_mission(timeout_s=RESUME_DOWNLOAD_S)
        except (LinkError, MissionDownloadError) as exc:
            self.log.warning("cannot download the vehicle's mission (%s): planning afresh", exc)
            return False
        current = st.mission_current if st.mission_current is not None else 1
        cells = [self.spec.latlon_to_cell(it.lat, it.lon) for it in items[max(current, 1):]]
        if len(items) < 2 or not cells or cells[-1] != self.goal:
            return False
        here = self.cell()
        route = [here] + [c for c in cells if c != here]
        if not _clear_line(self.world.blocked, self._position_rc(), route[min(1, len(route) - 1)]) or any(
                not _clear_line(self.world.blocked, (a[0] + 0.5, a[1] + 0.5), b) for a, b in zip(route[1:], route[2:])):
            return False
        result = PlanResult("ok", route, path_length(route), route, path_length(route), -1, [], 0.0, None,
                            {"algorithm": "resumed"}, [])
        self.planned_round = None  # not known: fish it runs into give way as if it could not
        self.mission_last_seq = len(items) - 1
        first, last = self._waypoint_times(result, self.link.fleet_time())
        stops = _stops(route, first, last, origin=self._position_rc())
        self.track, times = _timed_track(stops)
        self.schedule = Schedule(stops)
        self.plan = self._plan_payload("planned", result, self.track, times)
        self._publish_plan()
        self._set_state(RUNNING, f"resumed the vehicle's mission at item {current} of {len(items) - 1}, "
                                 f"plan {self.seq}, nothing uploaded")
        return True

    def _wait(self, stop: threading.Event, wait) -> bool:
        while not stop.is_set():
            try:
                wait(1.0)
                return True
            except LinkError:
                continue
        return False

    def _loop(self, stop: threading.Event) -> None:
        self.start_by = None
        if not self._resume():
            self.start_by = time.monotonic() + START_WAIT_S
            waiting = self.fleet.waiting_for(self.fish.id)
            if waiting:
                self.log.info("first plan after those of fish %s", ", ".join(map(str, waiting)))
        while not stop.is_set():
            self.step(time.monotonic())
            stop.wait(TICK_S)

    def _check_start(self, now: float) -> None:
        """Plan the first route once every fish that outranks this one has a plan.

        After `START_WAIT_S` only the fish that are up (heard from, on the bus)
        are waited for, `START_WAIT_S` longer: one fish offline must not make all
        the others time out together and plan at once.
        """
        waiting = self.fleet.waiting_for(self.fish.id)
        if waiting and now < self.start_by:
            return
        if waiting and now < self.start_by + START_WAIT_S and self.fleet.waiting_for(self.fish.id, live_only=True):
            return
        if waiting:
            self.log.warning("no plan from fish %s after %.0f s: planning without them",
                             ", ".join(map(str, waiting)), START_WAIT_S)
        self.start_by = None
        self.request_replan("start", now=0.0, urgent_at=-math.inf)

    def step(self, now: float) -> None:
        """One tick: link health, sonar, fleet events, replanning, arrival, pose."""
        if self._check_link():
            return
        self._ingest_sonar()
        self._ingest_events()
        if self.start_by is not None:
            self._check_start(now)
        if self.state == RUNNING:
            self._check_progress()
            self._check_moving()
        if self.replan_due is not None and now >= self.replan_due and self.link.fleet_time() >= self.observe_until:
            self.replan_due = None
            self.replan(self.replan_reason, urgent=self.link.fleet_time() >= self.replan_urgent_at)
        if self.plan is not None and self.bus is not None and now - self._last_plan_put >= PLAN_REPEAT_S:
            # the same plan again (same seq): peers that joined, or whose link came up, since it was
            # first published have it without a query; readers drop the duplicate
            self._last_plan_put = now
            self.bus.publish("plan", dict(self.plan))
        if now - self._last_status >= STATUS_PERIOD_S:
            self._publish_status()
        self._publish_pose(to_bus=now - self._last_pose >= POSE_PERIOD_S)
        if now - self._last_pose >= POSE_PERIOD_S:
            self._last_pose = now

    # ---- world ---------------------------------------------------------------

    def cell(self) -> Cell:
        p = self.link.state.position
        return self.spec.latlon_to_cell(p.lat, p.lon)

    def _ignore_cells(self) -> set[Cell]:
        """Cells around the other fish: their echoes are fish, not obstacles.

        Two cells each way: a remote fish's pose is up to half a second old.
        """
        out = set()
        for r, c in self.fleet.positions(exclude=self.fish.id):
            out.update((r + dr, c + dc) for dr in range(-2, 3) for dc in range(-2, 3))
        return out

    def _ingest_sonar(self) -> None:
        ignore = None
        total = Change()
        for reading in _drain(self.link.obstacles):
            pos = reading.position
            try:
                if pos is None or reading.heading_deg is None:
                    raise BadScan("no pose yet")
                scan = Scan.from_reading(reading)
            except BadScan as exc:
                self.sonar_rejected += 1
                self.log.debug("sonar message rejected: %s", exc)
                continue
            if ignore is None:
                ignore = self._ignore_cells()
            n, e = self.spec.latlon_to_ne(pos.lat, pos.lon)
            dt = max(0.0, reading.time_s - pos.time_s) * self.link.clock.rate  # vehicle seconds since the fix
            n, e = n + pos.vn_mps * dt, e + pos.ve_mps * dt
            if abs(reading.yaw_rate_dps) > SONAR_MAX_YAW_RATE_DPS:
                self.sonar_skipped += 1  # the beams' bearings are too uncertain while turning fast
                continue
            if reading.heading_time_s is not None:  # bring the heading to the ping's time too
                dt_h = max(0.0, reading.time_s - reading.heading_time_s) * self.link.clock.rate
                scan = dataclasses.replace(scan, bearings_deg=tuple(
                    b + reading.yaw_rate_dps * dt_h for b in scan.bearings_deg))
            ch = self.world.integrate(scan, n, e, ignore, now=self.link.fleet_time())
            total.blocked |= ch.blocked
            total.cleared |= ch.cleared
        if total:
            self._on_map_change(total, source="sonar")
            if self.bus is not None:
                self.bus.publish("obstacles", self._obstacles_payload(total))

    def _on_map_change(self, change: Change, source: str) -> None:
        if change.blocked:
            self.log.info("%s: obstacle cells added %s", source, sorted(map(list, change.blocked)))
        if change.cleared:
            self.log.info("%s: cells cleared %s", source, sorted(map(list, change.cleared)))
        if self.state == HOLDING:
            self.request_replan("map changed")  # the fish is still: the rate limit may pace these
            return
        n = self.cfg.companion.obstacle_near_path_cells
        near = {(r + dr, c + dc) for r, c in change.blocked for dr in range(-n, n + 1) for dc in range(-n, n + 1)}
        ahead = self._remaining_track()
        # close ahead, a cell next to the track counts too: a moving obstacle may step onto it
        close = {(r + dr, c + dc) for r, c in change.blocked for dr in (-1, 0, 1) for dc in (-1, 0, 1)}
        hit = near.intersection(ahead)
        if ahead:
            here = self._position_rc()
            hit |= close.intersection(itertools.takewhile(
                lambda c: math.dist(_centre(c), here) <= CLOSE_AHEAD_CELLS, ahead))
        if not hit:
            crossing = self._moving_crossing() if change.blocked else None
            if crossing is not None:
                self.request_replan(f"moving obstacle across the path at {list(crossing)}", urgent_at=-math.inf)
            return
        reason = f"obstacle at {sorted(map(list, hit))[0]} near the path"
        rc = self._position_rc()
        # in front of the fish: on its side of the line through it, square to its way along the track
        # (a moving obstacle beside the track may step onto it; one behind the fish is no danger)
        nxt = ahead[min(2, len(ahead) - 1)] if ahead else self.cell()
        way = (nxt[0] + 0.5 - rc[0], nxt[1] + 0.5 - rc[1])
        def offset(c: Cell) -> tuple[float, float]:
            return c[0] + 0.5 - rc[0], c[1] + 0.5 - rc[1]

        in_front = [c for c in change.blocked if offset(c)[0] * way[0] + offset(c)[1] * way[1] > 0.0]
        nearest = min(in_front, key=lambda c: math.hypot(*offset(c)), default=None)
        if self.state == RUNNING and nearest is not None and math.hypot(*offset(nearest)) <= STOP_DISTANCE_CELLS:
            if self._in_the_way() or self.world.moved_in(nearest):
                # it is coming (predicted here) or it just moved into water the sonar saw free:
                # stopping here would wait for it; get out of its way instead, at once
                self.log.warning("moving obstacle heading for the fish at %s: replanning at once", list(self.cell()))
                self.request_replan(reason, urgent_at=-math.inf, delay_s=0.0)
                return
            self._stop(f"obstacle at {list(nearest)} close ahead")
            self.request_replan(reason, urgent_at=-math.inf, delay_s=0.0)
        else:
            self.request_replan(reason, urgent_at=-math.inf)

    def _tight_prediction(self, t0: float, unsure: bool = True, obstacles=None) -> list[tuple[Cell, float, float]]:
        """The cells moving obstacles are predicted in, without a berth (`WorldView.predicted_reservations`)."""
        return self.world.predicted_reservations(t0, berth=0, speed_error=TIGHT_SPEED_ERROR,
                                                 pad_cells=TIGHT_PAD_CELLS, unsure=unsure, obstacles=obstacles)

    def _in_the_way(self) -> bool:
        """Whether a moving obstacle is predicted, within `GET_AWAY_S`, in the fish's cell or the next
        cells of its track (a fish that stops now brakes into the next one)."""
        t0 = self.link.fleet_time()
        cells = {self.cell(), *self._remaining_track()[:IN_THE_WAY_CELLS]}
        return any(c in cells and lo <= t0 + GET_AWAY_S for c, lo, _ in self._tight_prediction(t0))

    def _check_moving(self) -> None:
        """Every `MOVING_CHECK_S`: replan when a moving obstacle's prediction now crosses the plan ahead.

        Its reach widens while it is out of sight, and a new sighting moves it;
        a plan made when the planner had to drop the moving obstacles (no way
        round them) is left alone until the map changes.
        """
        t = self.link.fleet_time()
        if t - self._last_moving_check < MOVING_CHECK_S or self.replan_due is not None or not self.planned_round_moving:
            return
        self._last_moving_check = t
        crossing = self._moving_crossing()
        if crossing is not None:
            self.request_replan(f"moving obstacle across the path at {list(crossing)}", urgent_at=-math.inf,
                                delay_s=0.0)

    def _moving_crossing(self) -> Cell | None:
        """The first cell of the plan ahead where a moving obstacle whose way is known is predicted then."""
        if self.plan is None or self.state != RUNNING:
            return None
        t0 = self.link.fleet_time()
        held: dict[Cell, list[tuple[float, float]]] = {}
        # only obstacles whose way is known: a way fitted to two onsets may be diagonal noise, and
        # replanning round it sent fish on detours into the shuttle
        for c, lo, hi in self._tight_prediction(t0, unsure=False):
            held.setdefault(c, []).append((lo, hi))
        if not held:
            return None
        rest = self._remaining_plan()
        cells, times = rest["cells"], rest["times"]
        for k, c in enumerate(cells):
            if k == 0:
                continue  # the fish is there: `_in_the_way` is for that
            t_in, t_out = times[k], times[k + 1] if k + 1 < len(times) else math.inf
            if any(lo <= t_out and hi >= t_in for lo, hi in held.get(tuple(c), ())):
                return tuple(c)
        return None

    def _position_rc(self) -> tuple[float, float]:
        """The fish's fractional (row, col)."""
        p = self.link.state.position
        return self.spec.ne_to_rc(*self.spec.latlon_to_ne(p.lat, p.lon))

    def _stop(self, why: str, observe_s: float = STOP_OBSERVE_S) -> None:
        """Stop the fish where it is (POSHOLD) until the next mission starts; replan after ``observe_s`` (fleet)."""
        try:
            self.link.set_mode(MODE_POSHOLD)
            self.stopped = True
            self.observe_until = self.link.fleet_time() + observe_s
            self.log.warning("stopped: %s; watching %.1f s before the replan", why, observe_s)
        except LinkError as exc:
            self.log.error("could not stop (%s): %s", why, exc)

    def _ingest_events(self) -> None:
        while True:
            try:
                kind, payload = self.events.get_nowait()
            except queue.Empty:
                return
            if kind == "obstacles":
                # the reporter left out the cells round every fish it knew of; filtering its report by
                # the fish round here again would drop the very obstacle it stopped next to
                ch = self.world.add_reported(payload["cells"], {self.cell()},
                                             now=self.link.fleet_time(), cleared=payload.get("cleared", ()))
                if ch:
                    self._on_map_change(ch, source=f"fish {payload['fish']}")
            elif kind == "plan" and self.plan is not None and self.state == RUNNING:
                self._check_conflict(payload)
            elif kind == "plan" and self.state == HOLDING and self._may_open_the_way(payload):
                # a fish we planned around moved on or arrived: the way may be open now (a
                # holding fish's own no_path plan opens nothing, so two holders do not ping-pong)
                self.request_replan(f"fish {payload['fish']} {payload['status']} plan {payload['seq']}")

    def _may_open_the_way(self, other: dict) -> bool:
        """A new plan of a fish this one plans around (higher priority), moving on or arrived."""
        me, them = self.fish.id, other["fish"]
        return other["status"] in ("planned", "reached") and outranks(
            self.fleet.priority(them), them, self.fleet.priority(me), me)

    def _commit_until(self, now: float) -> float:
        """Until when (fleet clock) another fish's plan binds it (`COMMIT_CELLS`)."""
        return now + COMMIT_CELLS * self.sec_per_cell

    def _binding(self, other: dict) -> dict | None:
        """What of another fish's plan this fish's published plan must keep clear of (`FleetState.respected`).

        Not the committed cells of a lower-priority fish that planned without
        this fish's current plan (its ``planned_round`` has another seq of it):
        that fish replans round this plan when it hears it, and two fish that
        replanned at once must not both give way again. One that planned round
        it and still runs into it cannot get out of the way in time.
        """
        me = self.fish.id
        bound = self.fleet.respected(me, other, commit_until=self._commit_until(self.link.fleet_time()))
        if bound is None or self.fleet.respects_all(me, other):
            return bound
        known = other.get("planned_round")
        if known is not None and known.get(str(me)) != self.plan["seq"]:
            return None
        return bound

    def _check_conflict(self, other: dict) -> None:
        if other != self.fleet.latest_plan(other["fish"]):
            return  # a newer plan of that fish is in already
        other = self._binding(other)
        if other is None:
            return
        c = first_conflict(self._remaining_plan(), other, self._check_margin())
        if c is None:
            return
        ahead_s = c.t - self.link.fleet_time()
        if other["status"] != MOVING and ahead_s <= STOP_CONFLICT_CELLS * self.sec_per_cell:
            # a fish that stopped (no path) or arrived right on this fish's way: swimming on while the
            # replan is made and uploaded would take it into that fish
            self._stop(f"fish {other['fish']} {other['status']} at {list(c.cell)}, {max(ahead_s, 0.0):.1f} s ahead",
                       observe_s=0.0)
            self.request_replan(str(c), urgent_at=-math.inf, delay_s=0.0)
            return
        self.request_conflict_replan(str(c), c)

    # ---- planning --------------------------------------------------------

    def request_replan(self, reason: str, now: float | None = None, urgent_at: float = math.inf,
                       delay_s: float | None = None) -> None:
        """Debounced (``delay_s``, the replan debounce by default): the first trigger sets the time,
        later ones within the window join it.

        ``urgent_at`` is the fleet time from which this replan may not be
        deferred by the rate limit (``-inf`` for an obstacle: at once). A later
        trigger that is more urgent than the pending one brings its urgency
        (and its reason) to it, so an obstacle is never stuck behind a deferred
        conflict.
        """
        now = time.monotonic() if now is None else now
        if delay_s is None:
            delay_s = 0.0 if reason == "start" else self.cfg.companion.replan_debounce_s
        due = now + delay_s
        if self.replan_due is None:
            self.replan_due, self.replan_reason, self.replan_urgent_at = due, reason, urgent_at
            return
        self.replan_due = min(self.replan_due, due)
        if urgent_at < self.replan_urgent_at:
            self.replan_reason, self.replan_urgent_at = reason, urgent_at

    def request_conflict_replan(self, reason: str, conflict) -> None:
        """A conflict with a plan this fish respects: urgent `IMMINENT_CONFLICT_S` before it happens."""
        self.request_replan(reason, urgent_at=conflict.t - IMMINENT_CONFLICT_S)

    def _check_margin(self) -> float:
        """The margin a published plan must keep to plans it respects before it is replanned."""
        return self.cfg.companion.safety_margin_s * CONFLICT_TOLERANCE

    def replan(self, reason: str, urgent: bool = True) -> None:
        """Plan from the current cell and fly it; a non-urgent replan waits while the rate limit is reached."""
        now = time.monotonic()
        while self.recent_replans and now - self.recent_replans[0] > 60.0:
            self.recent_replans.popleft()
        limit = self.cfg.companion.max_replans_per_min
        if len(self.recent_replans) >= (URGENT_REPLAN_FACTOR * limit if urgent else limit):
            self.log.warning("replan (%s) deferred: %d replans in the last minute", reason, len(self.recent_replans))
            self.request_replan(reason, now=now + 1.0, urgent_at=self.replan_urgent_at)
            return
        self.recent_replans.append(now)
        start = self.cell()
        if reason != "start":
            self.replans += 1
        self.log.info("replan: %s (from %s)", reason, list(start))
        result = self._plan(start)
        if result is None or not result.ok:
            self._hold(start, "no path to goal" if result is not None else "cannot plan")
            return
        if start == self.goal:
            self._reached()
            return
        self._execute(result)

    def _plan(self, start: Cell) -> PlanResult | None:
        if not self.spec.contains(start):
            self.log.error("fish is off the grid at %s: cannot plan", list(start))
            return None
        t0 = self.link.fleet_time()
        respected = self.fleet.plans_to_respect(self.fish.id, commit_until=self._commit_until(t0))
        self.planned_round = {str(p["fish"]): p["seq"] for p in respected}
        fleet = reservations_for(respected, t0, self.sec_per_cell,
                                 self.cfg.companion.safety_margin_s, wait_s=self.sec_per_cell)
        obstacles = self.world.moving_obstacles(t0)
        for ob in obstacles:
            self.log.info("moving obstacle near [%d, %d] at (%.2f, %.2f) cells/s: %s", *ob.rc, *ob.velocity,
                          "reserving its way" if ob.heading_known else "its way not known yet")
        wide = dataclasses.replace(fleet, intervals=fleet.intervals + tuple(
            self.world.predicted_reservations(t0, obstacles=obstacles)))
        tight = dataclasses.replace(fleet, intervals=fleet.intervals + tuple(
            self._tight_prediction(t0, obstacles=obstacles)))
        # most careful first: a berth round moving obstacles' predicted ways and round new obstacles;
        # each fallback drops one precaution rather than hold the fish (`tight` still keeps it out of
        # the cells a moving obstacle is predicted in: a fish already close must get away from there)
        attempts = [(self.world.planning_grid(t0, RECENT_OBSTACLE_S, berth=1), wide),
                    (self.world.blocked.copy(), wide), (self.world.blocked.copy(), tight),
                    (self.world.blocked.copy(), fleet)]
        result = None
        for k, (grid, res) in enumerate(attempts):
            grid[start] = False  # the fish is here, whatever the evidence says
            grid[self.goal] = self.world.blocked[self.goal]
            try:
                result = plan_path(grid, start, self.goal, **self.cfg.planner.kwargs(),
                                   reservations=res if res.intervals else None)
            except ValueError as exc:
                self.log.error("cannot plan: %s", exc)
                return None
            if result.ok:
                break
        self.planned_round_moving = k < len(attempts) - 1
        self.log.info("planned: %s cells, length %.2f cells, smoothed %.2f, %d waypoints, %.1f ms",
                      len(result.cells), result.length, result.smoothed_length,
                      len(result.waypoints), result.elapsed_s * 1e3) if result.ok else None
        return result

    def _waypoint_times(self, result: PlanResult, t0: float) -> tuple[dict[Cell, float], dict[Cell, float]]:
        """When the fish arrives at and leaves each waypoint (fleet clock; they differ by a planned wait)."""
        if result.times:
            first = {c: result.times[i] for i, c in reversed(list(enumerate(result.cells)))}
            last = {c: result.times[i] for i, c in enumerate(result.cells)}
            return first, last
        wps = result.waypoints
        first, last, t = {}, {}, t0
        for i, c in enumerate(wps):
            if i:
                t += math.dist(wps[i - 1], c) * self.sec_per_cell
            first[c] = last[c] = t
        return first, last

    def _execute(self, result: PlanResult) -> None:
        origin = self._position_rc()
        # the fish is in the first waypoint's cell and swims straight on from where it is, unless
        via_start = (_hold_times(result.cells, result.times, result.waypoints[:1])[0] > 0  # it must wait there
                     # the plan's first segment starts at the cell centre; from where the fish really is,
                     # the straight line to the next waypoint would touch a blocked cell or another fish's cells
                     or not _clear_line(self.world.blocked, origin, result.waypoints[1])
                     or self._first_leg_conflict(result, origin) is not None)
        waypoints = result.waypoints if via_start else result.waypoints[1:]
        holds = _hold_times(result.cells, result.times, waypoints)
        home = self.link.state.home
        items = waypoint_items([self.spec.cell_latlon(c) for c in waypoints], (home.lat, home.lon),
                               self.spec.depth_m)
        items = [items[0]] + [_with_hold(it, h) for it, h in zip(items[1:], holds)]
        upload = self.link.upload_mission(items)
        if not upload.ok:
            self.log.error("upload of %d items failed: %s after %.0f ms", len(items), upload.error,
                           upload.elapsed_s * 1e3)
            self.request_replan("upload failed", now=time.monotonic() + 1.0,
                                urgent_at=-math.inf if self.stopped else math.inf)
            return
        self.log.info("uploaded %d items in %.0f ms (%d retries)", len(items), upload.elapsed_s * 1e3,
                      upload.retries)
        if not _clear_line(self.world.blocked, self._position_rc(), waypoints[0]):
            # the fish swam on during the upload and the new first segment is no longer clear from there:
            # starting the mission would take it through a blocked cell, so it stops and plans from here
            # (at speedup 4 on a loaded machine fish set off seconds after planning and hit charted rocks)
            self._stop("moved during the upload: the way to the first waypoint is no longer clear", observe_s=0.0)
            self.request_replan("moved during the upload", now=time.monotonic(), urgent_at=-math.inf, delay_s=0.0)
            return
        try:
            self._start_mission()
        except LinkError as exc:  # CommandRejected and CommandTimeout too
            self.log.error("could not start the mission: %s", exc)
            self.request_replan("mission start failed", now=time.monotonic() + 1.0,
                                urgent_at=-math.inf if self.stopped else math.inf)
            return
        self.mission_last_seq = len(items) - 1
        now = self.link.fleet_time()
        first, last = self._waypoint_times(result, now)
        # the route was timed from when planning began; the fish sets off only now, after the
        # upload (seconds of fleet time at a speedup), so publish when it will really be where
        late = max(now - first[result.waypoints[0]], 0.0)
        origin = self._position_rc()
        stops = [(p, arr + late, dep + late)
                 for p, arr, dep in _stops(result.waypoints, first, last, origin, via_start)]
        self.track, times = _timed_track(stops)
        self.schedule = Schedule(stops)
        self.plan = self._plan_payload("planned", result, self.track, times)
        self._publish_plan()
        self._set_state(RUNNING, f"plan {self.seq}: {len(waypoints)} waypoints")
        self._replan_if_conflicting(f"set off from ({origin[0]:.2f}, {origin[1]:.2f}) {late:.1f} s after planning")

    def _first_leg_conflict(self, result: PlanResult, origin: Point):
        """The conflict, if any, of the line from ``origin`` to the second waypoint with the plans this
        fish respects (the planner kept clear the line from the start cell's centre)."""
        first, last = self._waypoint_times(result, self.link.fleet_time())
        cells, times = _timed_track(_stops(result.waypoints, first, last, origin))
        mine = {"fish": self.fish.id, "cells": cells, "times": times}
        arrive = first[result.waypoints[1]]
        for other in self.fleet.plans_to_respect(self.fish.id, commit_until=self._commit_until(self.link.fleet_time())):
            c = first_conflict(mine, other, self._check_margin())
            if c is not None and c.t <= arrive:
                return c
        return None

    def _start_mission(self) -> None:
        st = self.link.state
        if self.cfg.companion.arm and not st.armed:
            self.link.arm()
        self.link.set_current(1)
        if st.custom_mode != MODE_AUTO or self.stopped:
            self.link.set_mode_until_accepted(MODE_AUTO, time.monotonic() + MODE_RETRY_S)
            self.stopped = False
        self.link.start_mission()

    def _hold(self, cell: Cell, why: str) -> None:
        try:
            self.link.set_mode(MODE_POSHOLD)
            self.stopped = True
        except LinkError as exc:
            self.log.error("could not switch to POSHOLD: %s", exc)
        self.track = []
        self.plan = self._still_payload("no_path", cell)
        self._publish_plan()
        self._set_state(HOLDING, f"{why}: holding at {list(cell)}, status no_path")

    def _reached(self) -> None:
        self.track = []
        self.plan = self._still_payload("reached", self.goal)
        self._publish_plan()
        self._set_state(REACHED, f"reached goal {list(self.goal)}")

    def _check_progress(self) -> None:
        cell = self.cell()
        gn, ge = self.spec.cell_center_ne(self.goal)
        st = self.link.state
        n, e = self.spec.latlon_to_ne(st.position.lat, st.position.lon)
        # MISSION_ITEM_REACHED of the last item may have gone by before this link existed (a restart):
        # the current item being the last one counts too
        done = (st.last_reached is not None and st.last_reached >= self.mission_last_seq) or (
            st.mission_current is not None and st.mission_current >= self.mission_last_seq)
        if math.hypot(n - gn, e - ge) <= REACHED_RADIUS_CELLS * self.spec.cell_m and done:
            self._reached()
            return
        self._check_schedule()
        off = _distance_to_track(self.spec.ne_to_rc(n, e), self._remaining_track() or self.track)
        if off * self.spec.cell_m > self.cfg.companion.off_path_margin_m:
            self.request_replan(f"off path by {off * self.spec.cell_m:.1f} m at {list(cell)}", urgent_at=-math.inf)

    def _check_schedule(self) -> None:
        """Republish the plan shifted in time when the fish runs late or early by `RETIME_SHARE` of the margin.

        The vehicle slows in turns and meets currents, so its real schedule
        drifts from the planned one; the fleet reserves against what is published.
        """
        now = self.link.fleet_time()
        cell = self.cell()
        cells, times = self.plan["cells"], self.plan["times"]
        k = self._track_index(cell, cells)
        lag = self.schedule.lag(self._position_rc(), now)
        if abs(lag) <= max(RETIME_SHARE * self.cfg.companion.safety_margin_s, RETIME_MIN_S) or k + 1 >= len(cells):
            return
        self.schedule.shifted(lag)
        self.seq += 1
        self.plan = {**self.plan, "seq": self.seq, "stamp": now,
                     "cells": cells[k:], "times": [t + lag for t in times[k:]]}
        self._publish_plan()
        self._replan_if_conflicting(f"running {lag:+.1f} s off schedule")

    def _replan_if_conflicting(self, why: str) -> None:
        """After this fish published a plan re-timed, or set off from where it really is: replan if that
        conflicts with what binds it (`_binding`)."""
        for plan in self.fleet.latest_plans(exclude=self.fish.id):
            other = self._binding(plan)
            c = None if other is None else first_conflict(self.plan, other, self._check_margin())
            if c is not None:
                self.request_conflict_replan(f"{why}: {c}", c)
                return

    @staticmethod
    def _track_index(cell: Cell, cells) -> int:
        return min(range(len(cells)), key=lambda i: abs(cells[i][0] - cell[0]) + abs(cells[i][1] - cell[1]))

    def _remaining_track(self) -> list[Cell]:
        if not self.track:
            return []
        return self.track[self._track_index(self.cell(), self.track):]

    def _remaining_plan(self) -> dict:
        now = self.link.fleet_time()
        cells, times = self.plan["cells"], self.plan["times"]
        k = next((i for i in range(len(times) - 1) if times[i + 1] >= now), len(times) - 1)
        return {**self.plan, "cells": cells[k:], "times": times[k:]}

    # ---- link ------------------------------------------------------------

    def _check_link(self) -> bool:
        """True while the link is lost (nothing else to do); handles lost -> back."""
        lost = self.link.lost
        if lost and self.state != LOST:
            self._before_lost = self.state
            self._set_state(LOST, "link lost: vehicle silent")
        elif not lost and self.state == LOST:
            self._set_state(self._before_lost, "link back")
            if self._before_lost in (RUNNING, HOLDING):
                self.request_replan("link back", urgent_at=-math.inf)
        return lost

    # ---- payloads --------------------------------------------------------

    def _set_state(self, state: str, detail: str) -> None:
        self.state = state
        self.detail = detail
        self.log.info("%s (%s)", state, detail)
        self._publish_status()

    def _publish_status(self) -> None:
        """On every state change, and every `STATUS_PERIOD_S` with fresh counters (the monitor shows them)."""
        self._last_status = time.monotonic()
        state, detail = self.state, self.detail
        if self.bus is not None:
            self.bus.publish("status", {
                "schema": busmod.SCHEMA_STATUS, "fleet": self.cfg.fleet, "fish": self.fish.id,
                "stamp": self._stamp(), "state": state, "detail": detail,
                "replans": self.replans, "sonar_rejected": self.sonar_rejected, "sonar_skipped": self.sonar_skipped,
                "link": self.link.stats() if self.link is not None else {},
            })

    def _stamp(self) -> float:
        t = self.link.fleet_time() if self.link is not None else None
        return t if t is not None else time.time()

    def _plan_payload(self, status: str, r: PlanResult, cells: list[Cell], times: list[float]) -> dict:
        self.seq += 1
        wps = []
        for c in r.waypoints:
            lat, lon = self.spec.cell_latlon(c)
            wps.append({"lat": lat, "lon": lon, "depth": self.spec.depth_m, "row": c[0], "col": c[1]})
        return {
            "schema": busmod.SCHEMA_PLAN, "fleet": self.cfg.fleet, "fish": self.fish.id, "seq": self.seq,
            "stamp": self.link.fleet_time(), "status": status, "start": list(r.cells[0]), "goal": list(self.goal),
            "cells": [list(c) for c in cells], "times": times, "waypoints": wps,
            "length_m": path_length(r.waypoints) * self.spec.cell_m,
            "planner": {"algorithm": r.params.get("algorithm", "aco"), "ants": r.params.get("ants"),
                        "iterations": r.params.get("iterations"), "best_iteration": r.best_iteration,
                        "rho_final": r.rho_final, "elapsed_s": r.elapsed_s},
            "replans": self.replans,
            **({} if self.planned_round is None else {"planned_round": self.planned_round}),
        }

    def _still_payload(self, status: str, cell: Cell) -> dict:
        """A plan that holds ``cell`` and every cell within `TRACK_HALFWIDTH_CELLS` of where the fish is, for good."""
        self.seq += 1
        lat, lon = self.spec.cell_latlon(cell)
        near = {c for c in _cells_near(self._position_rc(), TRACK_HALFWIDTH_CELLS) if self.spec.contains(c)}
        cells = sorted(near - {cell}) + [cell]
        now = self.link.fleet_time()
        return {
            "schema": busmod.SCHEMA_PLAN, "fleet": self.cfg.fleet, "fish": self.fish.id, "seq": self.seq,
            "stamp": now, "status": status, "start": list(cell), "goal": list(self.goal),
            "cells": [list(c) for c in cells], "times": [now] * len(cells),
            "waypoints": [{"lat": lat, "lon": lon, "depth": self.spec.depth_m, "row": cell[0], "col": cell[1]}],
            "length_m": 0.0, "planner": {}, "replans": self.replans,
        }

    def _publish_plan(self) -> None:
        self._last_plan_put = time.monotonic()
        self.fleet.update_plan(self.plan)
        if self.bus is not None:
            self.bus.publish("plan", dict(self.plan))

    def _publish_pose(self, to_bus: bool) -> None:
        """Every tick into the local fleet state (siblings filter our echoes), ~2 Hz onto the bus."""
        s = self.link.state
        if s.position is None or self.link.fleet_time() is None:
            return
        r, c = self.cell()
        pose = {"schema": busmod.SCHEMA_POSE, "fleet": self.cfg.fleet, "fish": self.fish.id,
                "stamp": self.link.fleet_time(), "lat": s.position.lat, "lon": s.position.lon,
                "depth": s.position.depth_m, "heading": s.heading_deg, "row": r, "col": c, "state": self.state,
                "link": "lost" if self.link.lost else "ok", "armed": s.armed, "mode": s.custom_mode}
        self.fleet.update_pose(pose)
        if self.bus is not None and to_bus:
            self.bus.publish("pose", pose)

    def _obstacles_payload(self, change: Change) -> dict:
        return {"schema": busmod.SCHEMA_OBSTACLES, "fleet": self.cfg.fleet, "fish": self.fish.id,
                "stamp": self.link.fleet_time(), "cells": sorted(map(list, change.blocked)),
                "cleared": sorted(map(list, change.cleared))}


# --------------------------------------------------------------------------
# Helpers on cells and missions
# --------------------------------------------------------------------------


def _drain(q: queue.Queue, limit: int = 500) -> list:
    out = []
    while len(out) < limit:
        try:
            out.append(q.get_nowait())
        except queue.Empty:
            break
    return out


def _centre(cell: Cell) -> Point:
    return (cell[0] + 0.5, cell[1] + 0.5)


def _cell_of(p: Point) -> Cell:
    return (math.floor(p[0]), math.floor(p[1]))


def _stops(waypoints: list[Cell], first: dict[Cell, float], last: dict[Cell, float],
           origin: Point | None = None, via_start: bool = False) -> list[Stop]:
    """The points the fish swims through, with arrival and departure times (fleet clock).

    The waypoints' centres (``first``/``last``: `FishAgent._waypoint_times`);
    with ``origin``, from where the fish really is: straight on to the second
    waypoint, or back through the first one's centre when its mission has a
    waypoint there (``via_start``). A fish sets off up to a cell from its start
    cell's centre (it swims on while the plan is made and uploaded), and what
    the fleet keeps clear must be the line it swims.
    """
    stops = [(_centre(c), first[c], last[c]) for c in waypoints]
    if origin is None:
        return stops
    t = first[waypoints[0]]
    return [(origin, t, t)] + (stops if via_start or len(stops) == 1 else stops[1:])


def _timed_track(stops: list[Stop]) -> tuple[list[Cell], list[float]]:
    """The cells the fish sweeps along its stops, and when it enters each (fleet clock).

    The fish swims the straight segments between waypoints, not the grid path,
    so this (not the planner's cells) is what the fleet must keep clear: every
    cell a band `TRACK_HALFWIDTH_CELLS` either side of each segment touches,
    entered when the fish's projection on the segment reaches the cell centre's
    (at least when the cell before it was entered), leaving at each stop's
    departure time (waits included).
    """
    cells, times = [_cell_of(stops[0][0])], [stops[0][1]]
    for (a, _, ta), (b, tb, _) in zip(stops, stops[1:]):
        dr, dc = b[0] - a[0], b[1] - a[1]
        length2 = dr * dr + dc * dc or 1.0

        def along(c: Cell, a=a, dr=dr, dc=dc, length2=length2) -> float:
            return min(max(((c[0] + 0.5 - a[0]) * dr + (c[1] + 0.5 - a[1]) * dc) / length2, 0.0), 1.0)

        for c in sorted(_band(a, b, TRACK_HALFWIDTH_CELLS) - {_cell_of(a)}, key=along):
            if c != cells[-1]:
                cells.append(c)
                times.append(max(times[-1], ta + along(c) * (tb - ta)))
    return cells, times


def _cells_near(p: Point, radius: float) -> set[Cell]:
    """Cells closer than ``radius`` (< 1) to point p: its own, and up to three round a corner it is near.

    >>> sorted(_cells_near((0.5, 0.5), 0.35)), sorted(_cells_near((0.9, 0.2), 0.35))
    ([(0, 0)], [(0, -1), (0, 0), (1, -1), (1, 0)])
    """
    r, c = _cell_of(p)
    out = set()
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            # distance from p to the square of cell (r + dr, c + dc), per axis
            gr = max(r + dr - p[0], 0.0, p[0] - (r + dr + 1))
            gc = max(c + dc - p[1], 0.0, p[1] - (c + dc + 1))
            if math.hypot(gr, gc) < radius:
                out.add((r + dr, c + dc))
    return out


def _band(a: Point, b: Point, halfwidth: float) -> set[Cell]:
    """Cells touched by a band of ``halfwidth`` (< 0.5) cells either side of the segment from point a to b."""
    length = math.dist(a, b)
    if length < 1e-9:
        return {_cell_of(a)}
    bearing = math.atan2(b[1] - a[1], -(b[0] - a[0]))
    pr, pc = (b[1] - a[1]) / length * halfwidth, (b[0] - a[0]) / length * halfwidth  # perpendicular offset
    out = set()
    for side in (-1.0, 0.0, 1.0):
        out.update(c for c, _ in ray_cells(a[0] + side * pr, a[1] - side * pc, bearing, length))
    return out


def _clear_line(grid: np.ndarray, rc: tuple[float, float], cell: Cell, halfwidth: float = 0.25) -> bool:
    """Whether a band of ``halfwidth`` cells around the segment from point ``rc`` to a cell centre is free.

    The cell that holds ``rc`` does not count: the fish is there, whatever the
    map says (as the planner frees its start cell), and the way out is all
    that matters.
    """
    rows, cols = grid.shape
    here = _cell_of(rc)
    return all(0 <= r < rows and 0 <= c < cols and not grid[r, c]
               for r, c in _band(rc, _centre(cell), halfwidth) if (r, c) != here)


def _distance_to_track(rc: tuple[float, float], track: list[Cell]) -> float:
    """Distance (cells) from a fractional (row, col) point to the nearest swept cell centre."""
    if not track:
        return 0.0
    return min(math.hypot(rc[0] - (r + 0.5), rc[1] - (c + 0.5)) for r, c in track)


def _hold_times(cells: list[Cell], times: list[float], waypoints: list[Cell]) -> list[float]:
    """Seconds to wait at each waypoint: the planned waits in its cell (0 without reservations)."""
    if not times:
        return [0.0] * len(waypoints)
    waits: dict[Cell, float] = {}
    for k in range(len(cells) - 1):
        if cells[k] == cells[k + 1]:
            waits[cells[k]] = waits.get(cells[k], 0.0) + times[k + 1] - times[k]
    return [waits.pop(w, 0.0) for w in waypoints]


def _with_hold(item: MissionItem, hold_s: float) -> MissionItem:
    """MAV_CMD_NAV_WAYPOINT param1 is the hold time at the waypoint (s)."""
    return item if hold_s <= 0 else MissionItem(**{**vars(item), "param1": float(round(hold_s, 2))})


# --------------------------------------------------------------------------
# The process
# --------------------------------------------------------------------------


class Companion:
    """The daemon process: a Zenoh session, the fleet state, one agent per configured fish."""

    def __init__(self, cfg: FleetConfig, use_bus: bool = True, priorities: dict[int, int] | None = None):
        """``priorities``: of the whole fleet, when ``cfg`` is a ``--fish`` selection of it."""
        self.cfg = cfg
        chart = load_map(cfg.chart) if cfg.chart else None  # checked against the grid by load_fleet
        plan_path(np.zeros((3, 3), bool), (0, 0), (2, 2), ants=2, iterations=2, seed=0)  # load the numba kernels now
        if priorities is None:
            priorities = {f.id: f.priority for f in cfg.fish}
        self.fleet_state = FleetState(priorities, cfg.companion.release_after_s)
        self.session = None
        self.bus = None
        if use_bus:
            import zenoh

            z = cfg.zenoh
            self.session = zenoh.open(busmod.zenoh_config(z.mode, z.listen, z.connect, z.config_file))
            self.bus = busmod.Bus(self.session, cfg.fleet, z.fleet_key)
        self.agents = [FishAgent(cfg, f, chart, self.fleet_state, self.bus) for f in cfg.fish]
        self.local_ids = {f.id for f in cfg.fish}
        self.stop = threading.Event()

    def run(self) -> None:
        threads = [threading.Thread(target=a.run, args=(self.stop,), name=f"fish-{a.fish.id}", daemon=True)
                   for a in self.agents]
        if self.bus is not None:
            for plan in self.bus.query_plans():  # the fleet as it stands (also our own plans before a restart)
                self.fleet_state.update_plan(plan)
            for a in self.agents:
                self.bus.announce(a.fish.id)
            threads.append(threading.Thread(target=self._dispatch, name="bus", daemon=True))
        for t in threads:
            t.start()
        log.info("companion ready: fleet %s, fish %s", self.cfg.fleet, sorted(self.local_ids))
        try:
            while not self.stop.wait(0.5):
                pass
        finally:
            self.stop.set()
            for t in threads:
                t.join(5.0)
            self.close()

    def _dispatch(self) -> None:
        """Bus inbox -> fleet state and agents (runs on its own thread, never in a Zenoh callback)."""
        while not self.stop.is_set():
            try:
                msg = self.bus.inbox.get(timeout=0.2)
            except queue.Empty:
                continue
            self.handle(msg)

    def handle(self, msg: busmod.Message) -> None:
        if msg.topic == "alive":
            self.fleet_state.set_alive(msg.fish, msg.data["alive"])
            if msg.fish not in self.local_ids:
                log.info("fish %d %s the bus", msg.fish, "joined" if msg.data["alive"] else "left")
            return
        others = [a for a in self.agents if a.fish.id != msg.fish]
        if msg.topic == "plan":
            # a local fish's plan is already in the fleet state; its siblings still need to hear of it
            if self.fleet_state.update_plan(msg.data) or msg.fish in self.local_ids:
                for a in others:
                    a.events.put(("plan", msg.data))
        elif msg.topic == "pose" and msg.fish not in self.local_ids:
            self.fleet_state.update_pose(msg.data)
        elif msg.topic == "obstacles" and (msg.data.get("cells") or msg.data.get("cleared")):
            for a in others:
                a.events.put(("obstacles", msg.data))

    def close(self) -> None:
        if self.bus is not None:
            self.bus.close()
        if self.session is not None:
            self.session.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="shoal companion", description="Run the companion daemon for the fleet.")
    ap.add_argument("--config", default="config/fleet.toml", help="fleet config (default config/fleet.toml)")
    ap.add_argument("--fish", type=int, nargs="+", metavar="ID", help="serve only these fish")
    ap.add_argument("-v", "--verbose", action="store_true", help="MAVLink-level detail")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(message)s", stream=sys.stdout)
    if not args.verbose:
        logging.getLogger("companion.mavlink").setLevel(logging.WARNING)
    import zenoh

    try:
        cfg = load_fleet(args.config)
        # every process must rank every fish alike, not only the ones it serves
        priorities = {f.id: f.priority for f in cfg.fish}
        if args.fish:
            cfg = cfg.select(args.fish)
        comp = Companion(cfg, priorities=priorities)
    except (ConfigError, ValueError) as exc:
        print(f"shoal companion: {exc}", file=sys.stderr)
        return 2
    except zenoh.ZError as exc:  # an endpoint zenoh cannot parse or bind
        z = cfg.zenoh
        print(f"shoal companion: {args.config}: zenoh: cannot open a session with listen={list(z.listen)} "
              f"connect={list(z.connect)}: {exc}", file=sys.stderr)
        return 2
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: comp.stop.set())
    comp.run()
    return 0


if __name__ == "__main__":
    sys.exit(main())
