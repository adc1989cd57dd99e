"""The companion daemon: one `FishAgent` per fish, one Zenoh session, one fleet state.

Data flow, per fish (one thread each, `companion.agent`)::

    VehicleLink (MAVLink in) --pose, OBSTACLE_DISTANCE--> FishCore (WorldView, FleetState)
        --PlanRoute--> planner --Upload--> VehicleLink.upload_mission (MAVLink out)
        --PublishPlan--> Bus (Zenoh out) --> other fish's FleetState

A dispatcher thread drains the bus inbox into the shared `FleetState` and
hands other fish's obstacle reports and plans to the agents. What a fish of this
process publishes, it hands to its siblings itself (`Companion.tell_siblings`):
the bus does not read it back.
"""

from __future__ import annotations

import argparse
import gc
import logging
import logging.handlers
import queue
import signal
import sys
import threading
import time

import numpy as np

from companion import bus as busmod
from companion import conflict, rays, thinbus
from companion.agent import guard
from companion.agent.executor import GUARD_PERIOD_S, FishAgent, guard_round
from companion.busloss import Heard
from companion.config import ConfigError, FleetConfig, load_fleet
from companion.fleet import FleetState
from companion.mavlink.reader import ReaderLoop
from companion.pacing import Pacer
from companion.planner import plan_path

log = logging.getLogger("shoal.companion")
_RECORDS: queue.SimpleQueue = queue.SimpleQueue()  # log records on their way to stdout (`_log_through_a_queue`)


GUARD_REPORT_S = 30.0
# Links read by one thread (`ReaderLoop`). A thread per link was 64 threads each woken 30 to 50 times a
# second, each wake-up waiting for the interpreter. With one thread for all 64 links, each upload item's
# answer waited for that thread, and twice in one run the first seven or nine links went silent together
# for 3 s. Eight threads of eight links, measured against one in the 64-fish ring (docs/failures.md):
# uploads 2.3 s against 2.6 s in the median, silences still seen, the guard and planning slower in the
# crowded minute; which is better is not settled.
LINKS_PER_READER = 8


def warm_kernels() -> None:
    """Compile every numba kernel a companion runs, or load it from numba's cache on disk: before the
    companion says it is ready, not at the first fish's first plan or ping."""
    plan_path(np.zeros((3, 3), bool), (0, 0), (2, 2), ants=2, iterations=2, seed=0)
    rays.warm_up()
    conflict.warm_up()
    guard.warm_up()


class Companion:
    """The daemon process: a Zenoh session, the fleet state, one agent per configured fish."""

    def __init__(self, cfg: FleetConfig, use_bus: bool = True, priorities: dict[int, int] | None = None):
        """``priorities``: of the whole fleet, when ``cfg`` is a ``--fish`` selection of it."""
        self.cfg = cfg
        chart = cfg.chart_grid()  # checked against the grid by load_fleet
        warm_kernels()
        if priorities is None:
            priorities = {f.id: f.priority for f in cfg.fish}
        self.fleet_state = FleetState(priorities, cfg.companion.release_after_s)
        self.fleet_ids = frozenset(priorities)
        self.session = None
        self.bus = None
        if use_bus:
            import zenoh

            z = cfg.zenoh
            if z.mode == "client":
                log.info("zenoh: client mode, waiting for a router at %s", ", ".join(z.connect) or "(none configured)")
            self.session = zenoh.open(busmod.zenoh_config(z.mode, z.listen, z.connect, z.config_file,
                                                          wait_for_router=True))
            # every companion reads both forms; it writes the compact one where the fleet's config says
            self.bus = thinbus.ThinBus(self.session, cfg.fleet, cfg.grid, z.fleet_key,
                                       write=z.plan_encoding == "compact")
        # the bus reader gives way to the fish's planning through it (`companion.pacing`)
        self.pacer = self.bus.pacer if self.bus is not None else Pacer()
        self.heard = Heard()  # the fish of other processes, by their samples (`companion.busloss`)
        # a reader thread for every `LINKS_PER_READER` fish's links
        self.readers = [ReaderLoop(f"mavlink-{i}") for i in range(-(-len(cfg.fish) // LINKS_PER_READER))]
        self.agents = [FishAgent(cfg, f, chart, self.fleet_state, self.bus, self.heard, self.pacer,
                                 siblings=self.tell_siblings, readers=self.readers[i // LINKS_PER_READER])
                       for i, f in enumerate(cfg.fish)]
        self.local_ids = {f.id for f in cfg.fish}
        self.stop = threading.Event()

    def run(self) -> None:
        threads = [threading.Thread(target=a.run, args=(self.stop,), name=f"fish-{a.fish.id}", daemon=True)
                   for a in self.agents]
        if self.bus is not None:
            for plan in self.bus.query_plans():  # the fleet as it stands (also our own plans before a restart)
                if self._foreign("plan", plan["fish"], plan) is None:
                    self.fleet_state.update_plan(busmod.Plan.from_payload(plan))
            for a in self.agents:
                self.bus.announce(a.fish.id)
            threads.append(threading.Thread(target=self._dispatch, name="bus", daemon=True))
        threads.append(threading.Thread(target=self._guard, name="guard", daemon=True))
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

    def _guard(self) -> None:
        """Every fish's guard (`guard_round`), on a thread of its own: the last line between two fish must
        not wait for either fish's thread."""
        rounds, longest, since = 0, 0.0, time.monotonic()
        last = since
        while not self.stop.wait(GUARD_PERIOD_S):
            began = time.monotonic()
            try:
                guard_round(self.agents, between_s=began - last)
            except Exception:  # noqa: BLE001 - the guard must go on for the next round; logged
                log.exception("guard check failed")
            rounds, longest, last = rounds + 1, max(longest, time.monotonic() - began), began
            if began - since >= GUARD_REPORT_S:  # how well it keeps up on a loaded machine
                log.info("guard: %d rounds in %.0f s, the longest %.2f s", rounds, began - since, longest)
                rounds, longest, since = 0, 0.0, began

    def _dispatch(self) -> None:
        """Bus inbox -> fleet state and agents (runs on its own thread, never in a Zenoh callback)."""
        while not self.stop.is_set():
            try:
                msg = self.bus.inbox.get(timeout=0.2)
            except queue.Empty:
                continue
            self.handle(msg)

    def _foreign(self, topic: str, fish: int, data: dict | None) -> str | None:
        """Why a valid payload is not of this fleet: a fish id the config does not have, cells off the grid."""
        if fish not in self.fleet_ids:
            return f"fish {fish} is not in this fleet"
        cells = data.get("cells", ()) if topic in ("plan", "obstacles") else ()
        off = next((c for c in cells if not self.cfg.grid.contains(tuple(c))), None)
        return None if off is None else f"fish {fish}: cell {off} is off the grid"

    def handle(self, msg: busmod.Message) -> None:
        if msg.fish not in self.fleet_ids and msg.topic == "alive":
            return  # a token of no fish of the fleet: nothing to count, nothing to do
        why = None if msg.topic == "alive" else self._foreign(msg.topic, msg.fish, msg.data)
        if why is not None:
            self.bus.reject(msg.topic, why)
            return
        if msg.topic == "alive":
            self.fleet_state.set_alive(msg.fish, msg.data["alive"])
            if msg.fish not in self.local_ids:
                log.info("fish %d %s the bus", msg.fish, "joined" if msg.data["alive"] else "left")
                if msg.data["alive"]:
                    # its latest plan, which nothing repeats: it joined, or its link (or ours) came back
                    self.bus.ask_plan(msg.fish)
            return
        if msg.fish in self.local_ids:
            return  # one of this process's fish, published elsewhere: its agent is what it says
        now = time.monotonic()
        self.heard.note(msg.fish, now)
        if msg.topic == "pose":
            self.fleet_state.update_pose(msg.data)
            self.tell_siblings(msg.fish, "pose", (msg.data, now))  # a sample of its clock (`companion.clocks`)
        elif msg.topic == "plan":
            plan = busmod.Plan.from_payload(msg.data)
            if self.fleet_state.update_plan(plan):  # once: it comes in both forms where the compact one is written
                self.tell_siblings(msg.fish, "plan", plan)
        elif msg.topic == "obstacles" and (msg.data.get("cells") or msg.data.get("cleared")):
            self.tell_siblings(msg.fish, "obstacles", msg.data)

    def tell_siblings(self, fish: int, kind: str, payload) -> None:
        """Hand a fish's pose, plan or obstacle report to every fish of this process but itself."""
        for a in self.agents:
            if a.fish.id != fish:
                a.events.append((kind, payload))

    def close(self) -> None:
        for readers in self.readers:  # after the agents, which close their links
            readers.close()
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
    writer = _log_through_a_queue(logging.DEBUG if args.verbose else logging.INFO)
    try:
        return _serve(args)
    finally:
        writer.stop()  # writes what is still queued


def _log_through_a_queue(level: int) -> logging.handlers.QueueListener:
    """Log to stdout from one writer thread: the fish's threads only queue their records. With 64
    fish logging to one stream, a dozen threads at a time waited for the handler's lock while its
    holder wrote, or waited for the interpreter in the middle of writing."""
    out = logging.StreamHandler(sys.stdout)
    out.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
    queued = _Enqueue(_RECORDS)
    queued.setFormatter(logging.Formatter("%(message)s"))  # the writer's formatter adds the rest
    logging.basicConfig(level=level, handlers=[queued])
    writer = logging.handlers.QueueListener(_RECORDS, out)
    writer.start()
    return writer


class _Enqueue(logging.handlers.QueueHandler):
    """A `QueueHandler` that does not take the handler's lock: putting on a `queue.SimpleQueue` is one
    call the interpreter makes at once. Under that lock, held while the record was formatted, dozens of
    the 64 fish's threads waited for a holder that waited for the interpreter."""

    def handle(self, record: logging.LogRecord) -> bool:
        rv = self.filter(record)
        if rv:
            self.emit(record)
        return rv


def _serve(args) -> int:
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
    # What is made by now (modules, compiled kernels, the config) lives as long as the process: frozen,
    # a full collection does not scan it. In a 64-fish companion full collections scanned 100,000 such
    # objects of 160,000 and took 120 to 300 ms, every fish's thread waiting meanwhile.
    gc.freeze()
    comp.run()
    return 0


if __name__ == "__main__":
    sys.exit(main())
