"""The ``fleet`` benchmark: 16 fish on 64 x 64, emulator + companion end to end.

Runs ``config/scenarios/fleet16.toml`` (64 x 64, 16 fish whose routes cross)
in the emulator at ``--speedup`` and the companion for the whole fleet
(``config/fleet16.toml``, rewritten to ephemeral ports under ``--out``): one
process, or ``--processes K`` processes serving a share of the fish each
(``--fish``; process k listens on its own endpoint and connects to those
before it, as companions on K machines would; with ``--router``, every
process runs in Zenoh ``client`` mode against one ``shoal router``, as
companions on separate vehicles would). It listens to every plan on
Zenoh, and reports from the emulator's ground truth (``--summary``) and the
plans heard:

* collisions (total and per fish) and whether every fish's final cell is its goal;
* planning: the number of plans each fish computed (a re-timed plan, the same
  route shifted in time, is counted apart) and the sum of the planner's
  ``elapsed_s`` over all computed plans;
* replans per fish (the companion's own count in its last plan);
* the closest approach of any two fish (centres, from the ground-truth log): the
  margin left above a collision, which is under half a cell;
* bus bytes per second per fish (payload bytes per topic over the wall time,
  heard by a subscriber on ``shoal/<fleet>/fish/*/*``): the JSON topics, and
  with ``--plan-encoding compact`` what a thin link carries (``cplan``,
  ``cpose``, ``obstacles``; the JSON topics are kept off it at the gateway);
* wall and simulated time.

Writes ``bench-fleet.json``, ``plans.jsonl``, ``sitl.log``, ``companion.log``
(``companion-k.log`` with several processes) and ``sitl-summary.json`` under
``--out``; with collisions, the plan each colliding fish followed. Exit code 0 only if every fish
arrived with zero collisions. Not part of the test suite (minutes of wall time).

Run it on its own with ``shoal bench fleet [--speedup 2 --processes K --out DIR]``
(or ``python -m companion.bench.fleet``); ``shoal bench`` runs it once at
``--speedup 2`` in a child process, for the fleet row of the targets and a
table per fish.
"""

from __future__ import annotations

import argparse
import bisect
import json
import math
import queue
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from companion import bus as busmod
from companion import compact
from companion.bench.core import TARGETS, Benchmark, BenchOptions, BenchOutput, Progress, Table, Target
from companion.config import ConfigError, load_fleet
from companion.daemon import warm_kernels
from companion.launch import COMPANION_READY, Launch, free_base, free_port

DEFAULT_SCENARIO = "config/scenarios/fleet16.toml"
DEFAULT_CONFIG = "config/fleet16.toml"


def rewrite_config(text: str, cfg, base: int, listen: str | None, connect: list[str] = (), mode: str = "peer",
                   plan_encoding: str | None = None) -> str:
    """The fleet config with fish i on ``base + 10 (i - 1)``, Zenoh in ``mode`` on ``listen`` (none: no
    listener, as a client has) connecting to ``connect``, plans in ``plan_encoding`` (None: as the
    config says), the chart made absolute."""
    ids = iter([f.id for f in cfg.fish])
    text = re.sub(r'(?m)^connection\s*=\s*".*"', lambda m: f'connection = "tcp:127.0.0.1:{base + 10 * (next(ids) - 1)}"',
                  text)
    text = re.sub(r"(?m)^listen\s*=.*$", f'listen = ["{listen}"]' if listen else "listen = []", text)
    text = re.sub(r'(?m)^mode\s*=\s*"(peer|client|router)"', f'mode = "{mode}"', text)
    text, n = re.subn(r"(?m)^connect\s*=.*$", "connect = [" + ", ".join(f'"{c}"' for c in connect) + "]", text)
    if n != 1:
        raise ConfigError(f"the fleet config needs exactly one [zenoh] connect = [...] line to rewrite, not {n}")
    if cfg.chart is not None:
        text = re.sub(r'(?m)^chart\s*=.*$', f'chart = "{cfg.chart.resolve()}"', text)
    if plan_encoding is not None:
        text = re.sub(r"(?m)^plan_encoding\s*=.*\n", "", text)
        text = re.sub(r"(?m)^\[zenoh\]\s*$", f'[zenoh]\nplan_encoding = "{plan_encoding}"', text)
    return text


class Traffic:
    """Payload bytes and messages per topic, counted in a Zenoh callback (a dict update, no blocking)."""

    THIN = ("cplan", "cpose", "obstacles")  # what crosses a thin link in a compact fleet
    JSON = ("plan", "pose", "obstacles", "status")

    def __init__(self):
        self.bytes: dict[str, int] = {}
        self.messages: dict[str, int] = {}
        self.largest: dict[str, int] = {}
        self.compact_plans: list[tuple[int, bytes]] = []  # (fish, payload): sized by waypoints afterwards

    def count(self, sample) -> None:
        parsed = busmod.parse_key(str(sample.key_expr))
        if parsed is None:
            return
        topic, n = parsed[2], len(sample.payload.to_bytes())
        self.bytes[topic] = self.bytes.get(topic, 0) + n
        self.messages[topic] = self.messages.get(topic, 0) + 1
        self.largest[topic] = max(self.largest.get(topic, 0), n)
        if topic == "cplan":
            self.compact_plans.append((parsed[1], sample.payload.to_bytes()))

    def report(self, wall_s: float, fish: int, cfg) -> dict:
        """Bytes per second per fish, per topic and for the JSON topics and the thin link's; the largest
        compact plan of each number of waypoints."""
        rate = {t: round(b / wall_s / fish, 1) for t, b in sorted(self.bytes.items())}
        by_waypoints: dict[int, int] = {}
        for fid, data in self.compact_plans:
            n = len(compact.decode_plan(data, cfg.fleet, fid, cfg.grid, cfg.zenoh.fleet_key).waypoints)
            by_waypoints[n] = max(by_waypoints.get(n, 0), len(data))
        return {"compact_plan_largest_bytes_by_waypoints": dict(sorted(by_waypoints.items())),"B_per_s_per_fish": rate, "messages": dict(sorted(self.messages.items())),
                "mean_bytes": {t: round(self.bytes[t] / self.messages[t]) for t in sorted(self.bytes)},
                "largest_bytes": dict(sorted(self.largest.items())),
                "json_B_per_s_per_fish": round(sum(rate.get(t, 0.0) for t in self.JSON), 1),
                "thin_B_per_s_per_fish": round(sum(rate.get(t, 0.0) for t in self.THIN), 1)
                if "cplan" in rate else None}


def split(ids: list[int], k: int) -> list[list[int]]:
    """``ids`` dealt round-robin into ``k`` groups (so each process has fish of both directions)."""
    return [ids[i::k] for i in range(k) if ids[i::k]]


def computed(plans: list[dict]) -> list[dict]:
    """The plans a fish actually computed: status planned, not a re-timing of its previous plan."""
    out, last = [], {}
    for p in sorted(plans, key=lambda p: (p["fish"], p["seq"])):
        prev = last.get(p["fish"])
        if p["status"] == "planned" and not (prev is not None and prev["status"] == "planned"
                                             and prev["planner"] == p["planner"]):
            out.append(p)
        last[p["fish"]] = p
    return out


def active_plan(plans: list[dict], fish: int, t: float) -> dict | None:
    """The plan fish ``fish`` was following at fleet time ``t``: its highest seq stamped by then."""
    mine = [p for p in plans if p["fish"] == fish and p["stamp"] <= t]
    return max(mine, key=lambda p: p["seq"]) if mine else None


def planned_cell(plan: dict, t: float) -> list[int]:
    """The cell a plan has its fish in at fleet time ``t``."""
    k = bisect.bisect_right(plan["times"], t) - 1
    return plan["cells"][max(k, 0)]


def closest_approach(log_path: Path) -> dict | None:
    """The two fish that came closest (centre to centre, metres) in a ground-truth log, and when."""
    best, tick, t_tick = None, {}, None
    with log_path.open(encoding="utf-8") as f:
        for line in f:
            r = json.loads(line)
            if "north" not in r:
                continue
            if r["t"] != t_tick:
                tick, t_tick = {}, r["t"]
            here = (r["north"], r["east"])
            for other, there in tick.items():
                d = math.dist(here, there)
                if best is None or d < best["distance_m"]:
                    best = {"distance_m": round(d, 3), "t": r["t"], "fish": sorted((r["fish"], other))}
            tick[r["fish"]] = here
    return best


def explain_collisions(events: list[dict], plans: list[dict], unix_start_s: float) -> list[str]:
    """One line per fish in each collision: the plan it followed, and where that plan had it then.

    A fish far from its planned cell was off schedule; two fish in their
    planned cells mean the plans themselves came too close.
    """
    lines, seen = [], set()
    for ev in events:
        if ev.get("event") != "collision":
            continue
        pair = (ev["t"], frozenset((ev["fish"], ev.get("other"))) if ev["kind"] == "fish" else ev["fish"])
        if pair in seen:  # the emulator reports a contact between two fish once for each
            continue
        seen.add(pair)
        t = unix_start_s + ev["t"]
        what = f"fish {ev['other']}" if ev["kind"] == "fish" else ev["kind"]
        lines.append(f"  t={ev['t']:.1f} s: fish {ev['fish']} hit {what} at {ev['cell']}")
        for fid in (ev["fish"], ev["other"]) if ev["kind"] == "fish" else (ev["fish"],):
            p = active_plan(plans, fid, t)
            if p is None:
                lines.append(f"    fish {fid}: no plan yet")
                continue
            lines.append(f"    fish {fid}: plan {p['seq']} ({p['status']}, {t - p['stamp']:.1f} s old) "
                         f"has it in {planned_cell(p, t)}")
    return lines


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="shoal bench fleet", description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default=DEFAULT_SCENARIO)
    ap.add_argument("--config", default=DEFAULT_CONFIG)
    ap.add_argument("--speedup", type=float, default=2.0, help="emulator speedup (default 2)")
    ap.add_argument("--timeout", type=float, default=600.0, help="wall seconds before giving up (default 600)")
    ap.add_argument("--out", default="bench-fleet-out", help="output directory (default bench-fleet-out/)")
    ap.add_argument("--processes", type=int, default=1, metavar="K",
                    help="companion processes, the fish dealt among them (default 1)")
    ap.add_argument("--router", action="store_true",
                    help="companions in Zenoh client mode through one `shoal router`, as on separate vehicles")
    ap.add_argument("--plan-encoding", choices=("json", "compact"), default=None,
                    help="[zenoh] plan_encoding for the run (default: the config's)")
    args = ap.parse_args(argv)
    if args.processes < 1:
        ap.error(f"--processes must be at least 1, not {args.processes}")
    try:
        cfg = load_fleet(args.config)
    except ConfigError as exc:
        print(f"bench_fleet: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    count = max(f.id for f in cfg.fish) + 1
    base = free_base(count)
    groups = split(sorted(f.id for f in cfg.fish), args.processes)
    emulator = {base + 10 * i for i in range(count)}
    router = f"tcp/127.0.0.1:{_free_port_besides(emulator)}" if args.router else None
    endpoints = [router] if router else [f"tcp/127.0.0.1:{_free_port_besides(emulator)}" for _ in groups]
    companions = []  # (config path, fish ids or None for all, log path)
    for k, group in enumerate(groups):
        path = out / ("fleet.toml" if len(groups) == 1 else f"fleet-{k}.toml")
        listen, connect = (None, [router]) if router else (endpoints[k], endpoints[:k])
        try:
            text = rewrite_config(Path(args.config).read_text(), cfg, base, listen, connect,
                                  mode="client" if router else "peer", plan_encoding=args.plan_encoding)
        except ConfigError as exc:
            print(f"bench_fleet: {args.config}: {exc}", file=sys.stderr)
            return 2
        path.write_text(text)
        log_name = "companion.log" if len(groups) == 1 else f"companion-{k}.log"
        companions.append((path, group if len(groups) > 1 else None, out / log_name))
    try:
        with Launch() as procs:
            if router:
                procs.router(router, log_path=out / "router.log")
            return _run(cfg, args, out, companions, base, endpoints, procs)
    except RuntimeError as exc:
        print(f"bench_fleet: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("bench_fleet: interrupted", file=sys.stderr)
        return 1


def _free_port_besides(ports: set[int]) -> int:
    """A free port that is not one of ``ports``: the emulator's are free until it starts, and a 64-fish
    run's companion once drew one of them for its Zenoh listener, and could not open it."""
    return next(p for p in iter(free_port, None) if p not in ports)


def _run(cfg, args, out: Path, companions, base: int, endpoints: list[str], procs: Launch) -> int:
    import zenoh

    procs.emulator(args.scenario, speedup=args.speedup, base_port=base, summary=out / "sitl-summary.json",
                   truth_log=out / "sitl-log.jsonl", log_path=out / "sitl.log")
    if len(companions) > 1:
        # the kernels are compiled here once and cached on disk for the companions to load: on a fresh
        # install 16 companions compiling them at once on two cores were not ready within a minute
        warm_kernels()
    # all companions start at once, then each is waited for: they start up side by side
    started = [procs.companion(path, fish=group or (), log_path=log_path, name=log_path.stem, ready=None)
               for path, group, log_path in companions]
    for comp in started:
        comp.wait_for(COMPANION_READY)
    goals = {f.id: f.goal for f in cfg.fish}
    plans: list[dict] = []
    latest: dict[int, dict] = {}
    conf = busmod.zenoh_config("client" if args.router else "peer", (), endpoints)
    conf.insert_json5("listen/endpoints", "[]")
    t0 = time.monotonic()
    traffic = Traffic()
    with zenoh.open(conf) as session:
        counter = session.declare_subscriber(f"shoal/{cfg.fleet}/fish/*/*", traffic.count)
        b = busmod.Bus(session, cfg.fleet, cfg.zenoh.fleet_key)
        # plans published before the subscription reached the companion: at least the latest of each fish
        heard = set()
        for p in b.query_plans():
            heard.add((p["fish"], p["seq"]))
            plans.append(p)
            latest[p["fish"]] = p
        while time.monotonic() - t0 < args.timeout:
            try:
                msg = b.inbox.get(timeout=0.25)
            except queue.Empty:
                msg = None
            if msg is not None and msg.topic == "plan" and (msg.fish, msg.data["seq"]) not in heard:
                heard.add((msg.fish, msg.data["seq"]))
                plans.append(msg.data)
                if msg.fish not in latest or msg.data["seq"] > latest[msg.fish]["seq"]:
                    latest[msg.fish] = msg.data
            if procs.exited():
                raise RuntimeError(f"a child process exited early; see the logs in {out}/")
            if all(latest.get(f, {}).get("status") == "reached" for f in goals):
                break
        b.close()
        counter.undeclare()
    wall_s = time.monotonic() - t0
    procs.stop()  # the emulator writes its summary as it stops
    with open(out / "plans.jsonl", "w", encoding="utf-8") as f:
        f.writelines(json.dumps(p) + "\n" for p in plans)
    return _report(out, goals, plans, latest, wall_s, args.speedup, len(companions), args.router,
                   traffic.report(wall_s, len(goals), cfg))


def _report(out: Path, goals, plans, latest, wall_s: float, speedup: float, processes: int,
            router: bool = False, bus: dict | None = None) -> int:
    summary_path = out / "sitl-summary.json"
    if not summary_path.exists():
        print(f"bench_fleet: the emulator wrote no summary ({summary_path})", file=sys.stderr)
        return 1
    truth = json.loads(summary_path.read_text())
    done = computed(plans)
    closest = closest_approach(out / "sitl-log.jsonl")
    per_fish = {}
    for fid in sorted(goals):
        s = truth["fish"].get(str(fid), {})
        mine = [p for p in done if p["fish"] == fid]
        per_fish[fid] = {
            "arrived": tuple(s.get("final_cell", ())) == tuple(goals[fid]),
            "final_cell": s.get("final_cell"), "collisions": s.get("collisions"),
            "plans_computed": len(mine),
            "retimed": sum(1 for p in plans if p["fish"] == fid) - len(mine)
                       - sum(1 for p in plans if p["fish"] == fid and p["status"] != "planned"),
            "replans": latest.get(fid, {}).get("replans"),
            "planning_s": sum(p["planner"].get("elapsed_s") or 0.0 for p in mine),
            "distance_m": s.get("distance_m"),
        }
    report = {
        "fish": len(goals), "speedup": speedup, "processes": processes, "router": router,
        "wall_s": round(wall_s, 1), "sim_time_s": truth["sim_time_s"],
        "collisions": truth["collisions"], "all_arrived": all(v["arrived"] for v in per_fish.values()),
        "plans_heard": len(plans), "plans_computed": len(done),
        "planning_s_total": round(sum(v["planning_s"] for v in per_fish.values()), 3),
        "replans_total": sum(v["replans"] or 0 for v in per_fish.values()), "closest_approach": closest,
        "bus": bus, "per_fish": per_fish,
    }
    (out / "bench-fleet.json").write_text(json.dumps(report, indent=1) + "\n")
    print(f"bench_fleet: {report['fish']} fish, speedup {speedup:g}, {processes} companion process"
          f"{'es' if processes > 1 else ''}{' (client mode, one router)' if router else ''}: "
          f"{report['wall_s']:.0f} s wall, "
          f"{report['sim_time_s']:.0f} s simulated, {report['collisions']} collisions, "
          f"all arrived: {'yes' if report['all_arrived'] else 'NO'}")
    print(f"  plans heard {report['plans_heard']}, computed {report['plans_computed']}, "
          f"total planning time {report['planning_s_total']:.3f} s, replans {report['replans_total']}")
    if bus is not None:
        thin = bus["thin_B_per_s_per_fish"]
        print(f"  bus: {bus['json_B_per_s_per_fish']:.1f} B/s per fish on the JSON topics"
              + (f", {thin:.1f} B/s per fish on a thin link (cplan, cpose, obstacles)" if thin is not None else "")
              + "; per topic " + ", ".join(f"{t} {r:.1f}" for t, r in bus["B_per_s_per_fish"].items()))
        sizes = bus["compact_plan_largest_bytes_by_waypoints"]
        if sizes:
            print("  largest compact plan by waypoints: " + ", ".join(f"{n}: {b} B" for n, b in sizes.items()))
    if closest is not None:
        print(f"  closest approach {closest['distance_m']:.2f} m (fish {closest['fish'][0]} and "
              f"{closest['fish'][1]}, t={closest['t']:.1f} s)")
    print(f"{'fish':>4} {'arrived':>7} {'final':>9} {'coll':>4} {'computed':>8} {'retimed':>7} {'replans':>7} "
          f"{'plan(ms)':>8} {'swum(m)':>7}")
    for fid, v in per_fish.items():
        print(f"{fid:>4} {'yes' if v['arrived'] else 'NO':>7} {str(v['final_cell']):>9} {v['collisions']!s:>4} "
              f"{v['plans_computed']:>8} {v['retimed']:>7} {v['replans']!s:>7} {v['planning_s'] * 1e3:>8.1f} "
              f"{v['distance_m'] or float('nan'):>7.1f}")
    if truth["collisions"]:
        log_path = out / "sitl-log.jsonl"
        events = [json.loads(line) for line in log_path.open(encoding="utf-8") if '"event"' in line]
        print("collisions, with the plan each fish followed:")
        print("\n".join(explain_collisions(events, plans, truth["unix_start_s"])))
    print(f"wrote {out}/bench-fleet.json, {out}/plans.jsonl")
    return 0 if report["all_arrived"] and report["collisions"] == 0 else 1


BENCH_SPEEDUP = 2.0


def fleet_work(opts: BenchOptions) -> int:
    return 1


def run_fleet(opts: BenchOptions, progress: Progress) -> BenchOutput:
    """One fleet run in a child process (``python -m companion.bench.fleet``), as `shoal bench`'s ``fleet``."""
    progress.step(f"16 fish on 64 x 64 at speedup {BENCH_SPEEDUP:g} (~80 s)", n=0)
    with tempfile.TemporaryDirectory(prefix="shoal-bench-fleet-") as tmp:
        proc = subprocess.run([sys.executable, "-m", "companion.bench.fleet", "--speedup", str(BENCH_SPEEDUP),
                               "--out", tmp], capture_output=True, text=True, check=False)
        path = Path(tmp) / "bench-fleet.json"
        report = json.loads(path.read_text()) if path.exists() else None
    progress.step(n=1)
    what, target = TARGETS[9]
    if report is None:
        tail = " ".join((proc.stderr or proc.stdout).strip().splitlines()[-2:])
        return BenchOutput([], [Target(what, target, f"run failed (exit {proc.returncode}): {tail}", False)])
    table = Table("fleet16", f"16 fish on 64 x 64 (emulator at speedup {BENCH_SPEEDUP:g}, one companion process)",
                  ["fish", "arrived", "collisions", "replans", "plans computed", "re-timed", "planning (ms)",
                   "swum (m)"])
    per_fish = report["per_fish"]
    for fid, v in per_fish.items():
        table.rows.append([fid, "yes" if v["arrived"] else "NO", v["collisions"], v["replans"], v["plans_computed"],
                           v["retimed"], f"{v['planning_s'] * 1e3:.0f}", f"{v['distance_m'] or float('nan'):.1f}"])
    replans = [v["replans"] or 0 for v in per_fish.values()]
    arrived = sum(v["arrived"] for v in per_fish.values())
    table.notes.append(f"config/scenarios/fleet16.toml with config/fleet16.toml; {report['wall_s']:.0f} s wall, "
                       f"{report['sim_time_s']:.0f} s simulated; collisions from the emulator's summary; planning "
                       f"is the sum of the planner's time over each fish's computed plans (re-timed plans are "
                       f"republished without planning).")
    closest = report.get("closest_approach") or {}
    measured = (f"{report['collisions']} collisions, {arrived}/{len(per_fish)} arrived; closest approach "
                f"{closest.get('distance_m', float('nan')):.2f} m; total planning "
                f"{report['planning_s_total']:.2f} s over {report['plans_computed']} plans; replans per fish "
                f"{min(replans)}-{max(replans)} (speedup {BENCH_SPEEDUP:g}, one run)")
    passed = report["all_arrived"] and report["collisions"] == 0
    return BenchOutput([table], [Target(what, target, measured, passed)])


BENCHMARK = Benchmark("fleet", "16 fish on 64 x 64: emulator + companion, collisions and planning",
                      fleet_work, run_fleet, main)


if __name__ == "__main__":
    sys.exit(main())
