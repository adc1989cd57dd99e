"""The I/O edge of one fish: its `VehicleLink`, the bus and the fleet state, driving its `FishCore`.

One thread per fish. Each tick it reads the link into a `VehicleView`, hands
the core one event per phase (link, what a replan under way came to, sonar,
what the fleet said, the clock, the periodic publishing) and carries out the
actions it returns; an action with an outcome is fed back as an event at once.

Except planning and the upload (`Job`): they take from a fraction of a second
to seconds (ten and more on a lossy link), and a fish that did nothing else
meanwhile heard the others' plans seconds late: in a 64-fish companion most
fish were in the middle of one most of the time, and a fish that stopped on
another's way was run into before that one read its hold. They run on a
thread of their own, the fish's ticks go on, and their outcome comes back to
the core at the first tick after they end. The planner gets its inputs taken
from the fish's world before it starts (`route_inputs`): the world changes
meanwhile.
"""

from __future__ import annotations

import collections
import logging
import queue
import threading
import time
from collections.abc import Callable

import numpy as np

from companion import bus as busmod
from companion.agent import events as ev
from companion.agent.core import FishCore
from companion.agent.guard import POSE_MAX_AGE_S, closing, why_tripped
from companion.agent.memory import FishLog
from companion.agent.planning import route_inputs, solve
from companion.busloss import Heard
from companion.config import FishConfig, FleetConfig
from companion.fleet import FleetState
from companion.mavlink import MODE_AUTO, MODE_POSHOLD
from companion.mavlink.link import LinkError, VehicleLink
from companion.mavlink.reader import ReaderLoop
from companion.mavlink.mission import MissionDownloadError
from companion.pacing import Pacer

log = logging.getLogger("shoal.companion")

TICK_S = 0.05
# The ticks of all the fish of one companion together, per second, at most (`tick_period`)
TICKS_PER_S_MAX = 640
AGENT_RESTART_S = 2.0
SONAR_BATCH = 500  # readings taken into one tick at most
GUARD_PERIOD_S = 0.1  # the guard thread checks every fish this often (`guard_round`)
BRAKE_AGAIN_S = 0.5
GUARD_LATE_MAX_S = 2.0
SLOW_ACTION_S = 0.5  # an action carried out on the fish's thread that takes longer is logged


class FishAgent:
    """Everything the companion does for one fish: the link, and its core's decisions carried out."""

    def __init__(self, cfg: FleetConfig, fish: FishConfig, chart: np.ndarray | None,
                 fleet: FleetState, bus: busmod.Bus | None, heard: Heard | None = None, pacer: Pacer | None = None,
                 siblings: Callable[[int, str, object], None] | None = None, readers: ReaderLoop | None = None):
        """``heard``: when the fish of other processes were last heard (the daemon's dispatcher notes them);
        ``pacer``: what the bus reader gives way to planning through (`companion.pacing`); ``siblings``:
        hands what this fish publishes (its id, the event kind, the payload) to the other fish of this
        process, which do not read it back from the bus; ``readers``: the thread that reads this fish's link
        with some of the companion's others (None: a thread of this fish's own)."""
        self.cfg, self.fish, self.fleet, self.bus = cfg, fish, fleet, bus
        self.readers = readers
        self.siblings = siblings if siblings is not None else (lambda fish, kind, payload: None)
        self.pacer = pacer if pacer is not None else Pacer()
        self.heard = heard if heard is not None else Heard()
        self.log = FishLog(log, {"fish": fish.id})
        self.tick_s = tick_period(len(cfg.fish))
        self.core = FishCore(cfg, fish, chart, fleet, seq=int(time.time() * 1000))
        self.link: VehicleLink | None = None
        # (kind, payload) from the dispatcher and the siblings: a deque, as 63 fish append to it, each
        # new pose twice a second, and a queue's lock at every put kept dozens of threads waiting
        self.events: collections.deque = collections.deque()
        self._job: Job | None = None  # the planning or upload under way
        self._fence_job: Job | None = None  # a fence download under way (`ev.DownloadFence.meanwhile`)
        self._tripped: tuple[str, float] | None = None  # (why, monotonic s) from the guard thread, for `step`
        self._do = {
            ev.Stop: self._stop, ev.PrepareStart: self._prepare_start, ev.StartMission: self._start_mission,
            ev.DownloadMission: self._download,
            ev.DownloadFence: self._download_fence,
            ev.PublishPlan: self._publish_plan, ev.PublishPose: self._publish_pose,
            ev.PublishObstacles: self._publish_obstacles, ev.PublishStatus: self._publish_status,
        }
        self._start = {ev.PlanRoute: self._plan, ev.Upload: self._upload}  # each carried out as a `Job`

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
                # their outcomes, on the link closed here, are of no use to the next one
                self._job = self._fence_job = None
                if self.link is not None:
                    self.link.close()
                    self.link = None

    def _connect(self, stop: threading.Event) -> bool:
        """Open the link and wait for heartbeat, a valid position, home and the fleet clock."""
        self.log.info("connecting to %s", self.fish.connection)
        while self.link is None and not stop.is_set():
            try:
                self.link = VehicleLink(self.fish.connection, self.fish.id, signing_key=self.fish.signing_key,
                                        on_position=self._position_heard, readers=self.readers)
            except LinkError as exc:
                self.log.warning("%s; retrying", exc)
                stop.wait(2.0)
        if not self._wait(stop, self.link.wait_heartbeat, "heartbeat"):
            return False
        self.carry_out(self.core.handle(ev.HeartbeatHeard(self.view())))
        if not self._wait(stop, self.link.wait_position, "position"):
            return False
        while self.link.fleet_time() is None or self.link.state.position is None:
            if stop.wait(0.1):  # a valid LOCAL_POSITION_NED may come before GLOBAL_POSITION_INT
                return False
        return True

    def _position_heard(self, pos, fleet_s: float | None) -> None:
        """Where this fish is, into the fleet's poses at every position message (on the link's reader
        thread): the other fish's guard must see it swim while its own thread waits seconds for a
        mission start or a stop (`companion.agent.guard`)."""
        if fleet_s is not None:
            self.fleet.poses.put(self.fish.id, pos.lat, pos.lon, pos.vn_mps, pos.ve_mps, fleet_s)

    def _wait(self, stop: threading.Event, wait, phase: str) -> bool:
        """``wait(1.0)`` until it succeeds; after each second the core hears how long (`ev.ConnectWaiting`)."""
        t0 = time.monotonic()
        while not stop.is_set():
            try:
                wait(1.0)
                return True
            except LinkError:
                link = self.link
                c = link.counters
                heard = ev.LinkHeard(link.connection, c.received, c.bad_data, link.foreign_autopilots())
                self.carry_out(self.core.handle(ev.ConnectWaiting(self.view(), phase, time.monotonic() - t0, heard)))
        return False

    def _loop(self, stop: threading.Event) -> None:
        self.carry_out(self.core.handle(ev.PositionValid(self.view())))
        while not stop.is_set():
            self.step()
            stop.wait(self.tick_s)

    def view(self) -> ev.VehicleView:
        """The vehicle as the link knows it now."""
        link = self.link
        return ev.VehicleView(time.monotonic(), link.fleet_time(), link.state, link.lost, link.clock.rate)

    def step(self) -> None:
        """One tick: link health, sonar, fleet events, the clock's checks, then publishing."""
        core = self.core
        self.carry_out(core.handle(ev.LinkCheck(self.view())))
        if core.lost:
            return  # nothing else to do: what arrives meanwhile waits in the queues
        tripped, self._tripped = self._tripped, None
        if tripped is not None:
            self.carry_out(core.handle(ev.GuardTripped(self.view(), tripped[0])))
        job = self._job
        if job is not None and job.done():
            self._job = None
            self.carry_out(core.handle(job.outcome()))
        job = self._fence_job
        if job is not None and job.done():
            self._fence_job = None
            self.carry_out(core.handle(job.outcome()))
        readings = _drain(self.link.obstacles, SONAR_BATCH)
        self.carry_out(core.handle(ev.SonarReadings(self.view(), tuple(readings))))
        self.carry_out(core.handle(ev.BusCheck(self.view(), self.heard.snapshot())))
        poses, plans, reports = _latest(_take_all(self.events))
        for payload in poses:
            self.carry_out(core.handle(ev.PoseHeard(self.view(), *payload)))
        for payload in reports:
            self.carry_out(core.handle(ev.ObstaclesHeard(self.view(), payload)))
        for plan in plans:
            self.carry_out(core.handle(ev.PlanHeard(self.view(), plan, fresh=True)))
        self.carry_out(core.handle(ev.ClockTick(self.view())))
        self.carry_out(core.handle(ev.PeriodicTick(self.view())))

    def watched(self, now: float) -> tuple[ev.VehicleView, tuple] | None:
        """The fish as the guard thread sees it (`guard_round`): its view and `Guard.under_way`, or None
        when there is nothing to watch (no link, lost, not under way, a brake asked for a moment ago)."""
        link, tripped = self.link, self._tripped
        if link is None or link.lost or (tripped is not None and now - tripped[1] < BRAKE_AGAIN_S):
            return None
        view = self.view()
        motion = self.core.guard.under_way(view)
        return None if motion is None else (view, motion)

    def brake(self, why: str, now: float) -> None:
        """On the guard thread: ask the vehicle for POSHOLD at once; this fish's thread takes the stop in
        at its next step (`ev.GuardTripped`: confirmed, its hold published, a replan)."""
        self.link.brake()
        self._tripped = (why, now)
        # the stop is logged again when the fish's own thread takes it in, which may be seconds later
        self.log.info("guard: POSHOLD asked (%s)", why)

    def carry_out(self, actions: list) -> None:
        """Each action in order; the core's answer to an outcome is carried out before the next action.
        Planning and the upload are started as a `Job` (the core has one under way at a time)."""
        for action in actions:
            start = self._start.get(type(action))
            if start is not None:
                self._job = Job(*start(action), name=f"fish-{self.fish.id}-{type(action).__name__}")
                continue
            began = time.monotonic()
            outcome = self._do[type(action)](action)
            took = time.monotonic() - began
            if took > SLOW_ACTION_S:
                # the fish's ticks wait meanwhile: the guard's brake does not, the rest of this fish does
                self.log.warning("%s took %.1f s", type(action).__name__, took)
            if outcome is not None:
                self.carry_out(self.core.handle(outcome))

    # ---- the vehicle -------------------------------------------------------

    def _stop(self, a: ev.Stop) -> ev.Stopped:
        began = time.monotonic()
        try:
            self.link.set_mode(MODE_POSHOLD)
        except LinkError as exc:
            return ev.Stopped(self.view(), a, str(exc), time.monotonic() - began)
        return ev.Stopped(self.view(), a, None, time.monotonic() - began)

    def _plan(self, a: ev.PlanRoute):
        """The planning (its inputs taken from the world now) and its outcome, `ev.Planned`."""
        core, kwargs = self.core, self.cfg.planner.kwargs()
        inputs = route_inputs(core.world, a.start, a.goal, a.t0, a.respected, core.mem.sec_per_cell,
                              self.cfg.companion.safety_margin_s, log=self.log, keep_off=a.keep_off)

        def work():
            with self.pacer.planning():
                return solve(inputs, kwargs, log=self.log)
        return work, lambda routing: ev.Planned(self.view(), a.start, routing.result, routing.round_moving)

    def _upload(self, a: ev.Upload):
        """The upload and its outcome, `ev.Uploaded`."""
        link, items = self.link, list(a.items)
        return (lambda: link.upload_mission(items)), lambda result: ev.Uploaded(self.view(), result)

    def _prepare_start(self, a: ev.PrepareStart) -> ev.StartPrepared:
        began = time.monotonic()
        step = "arm"
        try:
            if a.arm:
                self.link.arm()
            step = "current item"
            self.link.set_current(1)
        except LinkError as exc:  # CommandRejected and CommandTimeout too
            return ev.StartPrepared(self.view(), str(exc), step, time.monotonic() - began)
        return ev.StartPrepared(self.view(), None, "", time.monotonic() - began)

    def _start_mission(self, a: ev.StartMission) -> ev.MissionStarted:
        began = time.monotonic()
        auto_set = False
        step = "AUTO"
        try:
            with self.link.setting_off():  # a brake of the guard's meanwhile ends it (`CommandSuperseded`)
                if a.set_auto:
                    self.link.set_mode_until_accepted(MODE_AUTO, a.auto_by - time.monotonic())
                    auto_set = True
                step = "mission start"
                self.link.start_mission()
        except LinkError as exc:  # CommandRejected, CommandTimeout and CommandSuperseded too
            return ev.MissionStarted(self.view(), str(exc), auto_set, step, time.monotonic() - began)
        return ev.MissionStarted(self.view(), None, auto_set, "", time.monotonic() - began)

    def _download(self, a: ev.DownloadMission) -> ev.MissionDownloaded:
        return ev.MissionDownloaded(self.view(), *_read_items(self.link.download_mission, a.timeout_s))

    def _download_fence(self, a: ev.DownloadFence) -> ev.FenceDownloaded | None:
        if not a.meanwhile:
            return ev.FenceDownloaded(self.view(), *_read_items(self.link.download_fence, a.timeout_s))
        if self._fence_job is None:  # else the one under way reads the fence as it is
            download = self.link.download_fence
            self._fence_job = Job(lambda: _read_items(download, a.timeout_s),
                                  lambda read: ev.FenceDownloaded(self.view(), *read), name=f"fish-{self.fish.id}-fence")
        return None

    # ---- the fleet ---------------------------------------------------------

    def _publish_plan(self, a: ev.PublishPlan) -> None:
        if not a.repeat:
            self.fleet.update_plan(a.plan)
            self.siblings(self.fish.id, "plan", a.plan)
        if self.bus is not None:
            self.bus.publish_plan(a.plan, a.repeat)

    def _publish_pose(self, a: ev.PublishPose) -> None:
        """Every tick into the local fleet state (siblings filter our echoes), ~2 Hz to the siblings
        (a sample of this fish's clock each, `companion.clocks`) and onto the bus."""
        self.fleet.update_pose(a.pose, located=False)  # its link keeps it in the fleet's poses
        if a.to_bus:
            self.siblings(self.fish.id, "pose", (a.pose, time.monotonic()))
            if self.bus is not None:
                self.bus.publish("pose", a.pose)

    def _publish_obstacles(self, a: ev.PublishObstacles) -> None:
        payload = busmod.obstacles_payload(self.cfg.fleet, self.fish.id, self.link.fleet_time(), a.blocked, a.cleared)
        if payload["cells"] or payload["cleared"]:
            self.siblings(self.fish.id, "obstacles", payload)
        if self.bus is not None:
            self.bus.publish("obstacles", payload)

    def _publish_status(self, a: ev.PublishStatus) -> None:
        if self.bus is None:
            return
        t = self.link.fleet_time() if self.link is not None else None
        self.bus.publish("status", busmod.status_payload(
            self.cfg.fleet, self.fish.id, t if t is not None else time.time(), a.state, a.detail, a.replans,
            a.sonar_rejected, a.sonar_skipped, self.link.stats() if self.link is not None else {}, a.clock,
            dict(self.bus.rejected)))


def _read_items(download, timeout_s: float) -> tuple[tuple, str | None]:
    """(the items, None) of one download from the vehicle, or ((), why it failed)."""
    try:
        return tuple(download(timeout_s=timeout_s)), None
    except (LinkError, MissionDownloadError) as exc:
        return (), str(exc)


class Job:
    """One planning or upload, on a (daemon) thread of its own: ``work()`` there; once `done`,
    `outcome` on the fish's thread makes its event (``made(result)``, with the vehicle as it is then)
    or raises what ``work`` raised."""

    def __init__(self, work: Callable[[], object], made: Callable[[object], object], name: str):
        self._work, self._made = work, made
        self._result: object = None
        self._error: BaseException | None = None
        self._done = threading.Event()
        threading.Thread(target=self._run, name=name, daemon=True).start()

    def _run(self) -> None:
        try:
            self._result = self._work()
        except BaseException as exc:  # noqa: BLE001 - raised again on the fish's thread (`outcome`)
            self._error = exc
        finally:
            self._done.set()

    def done(self) -> bool:
        return self._done.is_set()

    def outcome(self):
        if self._error is not None:
            raise self._error
        return self._made(self._result)


def _latest(events: list) -> tuple[list, list, list]:
    """What the dispatcher queued, as the fish takes it in one tick: the latest pose and plan of each
    other fish, every obstacle report in order.

    A tick that planned, uploaded and started a route took seconds on a busy companion, and 63 fish
    had sent poses (2 a second each) and re-timed plans meanwhile: handled one by one, the backlog
    kept the next tick from the fish's own checks for seconds more (a replan asked for at once was
    taken 5 s later, in a 64-fish run). Only where each fish is now and its newest plan matter;
    a report's cells are each news.
    """
    poses: dict[int, tuple] = {}
    plans: dict[int, busmod.Plan] = {}
    reports = []
    for kind, payload in events:
        if kind == "pose":
            poses[payload[0]["fish"]] = payload
        elif kind == "plan":
            if payload.fish not in plans or payload.seq > plans[payload.fish].seq:
                plans[payload.fish] = payload
        else:
            reports.append(payload)
    return list(poses.values()), list(plans.values()), reports


def _take_all(events: collections.deque) -> list:
    """Everything appended so far (this fish's thread is the only one that takes)."""
    out = []
    while events:
        out.append(events.popleft())
    return out


def _drain(q: queue.Queue, limit: int | None = None) -> list:
    out = []
    while limit is None or len(out) < limit:
        try:
            out.append(q.get_nowait())
        except queue.Empty:
            break
    return out


def tick_period(fish: int) -> float:
    """Seconds between two ticks of a fish in a companion serving ``fish`` fish: `TICK_S`, and longer once
    all their ticks together would pass `TICKS_PER_S_MAX` a second (0.1 s for 64 fish). Each tick holds
    the interpreter for a while, and the guard thread, which must look ten times a second, waits its turn
    behind all of them: in the crowded middle of a 64-fish ring at 20 ticks a second per fish it looked
    once a second (28 to 32 rounds in 30 s), and a fish swam into one that stood still before it braked.

    >>> tick_period(1), tick_period(32), tick_period(64)
    (0.05, 0.05, 0.1)
    """
    return max(TICK_S, fish / TICKS_PER_S_MAX)


def guard_round(agents: list[FishAgent], between_s: float = GUARD_PERIOD_S) -> None:
    """One look of the guard thread at every fish of the companion (`companion.agent.guard`), ten times a
    second: a fish about to come too close to another is asked to stop at once. A fish's own thread may
    wait seconds for a mission start, or for its turn on a loaded interpreter (in 64-fish runs fish swam
    meanwhile into a fish that had stopped ahead), so this thread does not wait for it; and it checks
    every fish in one go of array arithmetic: checked one by one, each waited for the interpreter again,
    and a round took up to a second. Asked again after `BRAKE_AGAIN_S` while still closing (a mission
    start sent just before the brake sets the vehicle off again after it); a setting off under way on
    the fish's thread sends nothing more after a brake (`VehicleLink.setting_off`).

    ``between_s``: wall seconds since the round before. Each fish looks that much farther ahead (at
    most `GUARD_LATE_MAX_S`): the next look may come as late, and on a saturated interpreter the
    rounds come a second apart, not a tenth.

    A link whose reader has fallen behind (its telemetry queued on a saturated interpreter) reads the
    fleet clock behind by as much as its news is old: in a 64-fish run a fish whose upload took 13 s
    was seen a second late by its own guard, which braked it after it had touched a fish standing in
    its way. So the round takes the fleet's time as the median of the watched fish's clocks, and moves
    each fish on from where its link last put it at its velocity, by as much as its clock is behind
    (at most `POSE_MAX_AGE_S`), as the others' poses are moved on by their age (`Guard.others`)."""
    now = time.monotonic()
    watched = [(a, w) for a in agents for w in (a.watched(now),) if w is not None]
    if not watched:
        return
    clocks = np.array([view.fleet_s for _, (view, _) in watched])
    fleet_now = float(np.median(clocks))
    ids, there, w = watched[0][0].core.guard.others(watched[0][1][0], now=fleet_now)
    late = min(between_s, GUARD_LATE_MAX_S)
    v = np.array([m[1] for _, (_, m) in watched])
    behind = np.clip(fleet_now - clocks, 0.0, POSE_MAX_AGE_S)  # fleet s, as the velocities are per fleet s
    here = np.array([m[0] for _, (_, m) in watched]) + v * behind[:, None]
    horizon = np.array([m[2] + late * view.clock_rate for _, (view, m) in watched])
    found = closing(np.array([a.fish.id for a, _ in watched]), here, v, horizon, ids, there, w)
    # and those that turn at their next waypoint within the horizon, on the leg after it
    legs = [(i, leg) for i, ((a, (view, _)), hit) in enumerate(zip(watched, found)) if hit is None
            for leg in (a.core.guard.next_leg(view, tuple(here[i]), v[i], horizon[i]),) if leg is not None]
    if legs:
        turns = closing(np.array([watched[i][0].fish.id for i, _ in legs]), np.array([leg[1] for _, leg in legs]),
                        np.array([leg[2] for _, leg in legs]), np.array([horizon[i] - leg[0] for i, leg in legs]),
                        ids, there, w, np.array([leg[0] for _, leg in legs]))
        for (i, _), hit in zip(legs, turns):
            found[i] = hit
    for (a, _), hit in zip(watched, found):
        if hit is not None:
            a.brake(why_tripped(hit), now)
