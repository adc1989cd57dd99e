"""``python -m companion.bench_fleet``: the 16-fish fleet measurement (issue #5), emulator + companion end to end.

Runs ``config/scenarios/fleet16.toml`` (64 x 64, 16 fish whose routes cross)
in the emulator at ``--speedup`` and one companion process for the whole
fleet (``config/fleet16.toml``, rewritten to ephemeral ports under
``--out``), listens to every plan on Zenoh, and reports from the emulator's
ground truth (``--summary``) and the plans heard:

* collisions (total and per fish) and whether every fish's final cell is its goal;
* planning: the number of plans each fish computed (a re-timed plan, the same
  route shifted in time, is counted apart) and the sum of the planner's
  ``elapsed_s`` over all computed plans;
* replans per fish (the companion's own count in its last plan);
* wall and simulated time.

Writes ``bench-fleet.json``, ``plans.jsonl``, ``sitl.log``, ``companion.log``
and ``sitl-summary.json`` under ``--out``. Exit code 0 only if every fish
arrived with zero collisions. Not part of the test suite (minutes of wall time).
"""

from __future__ import annotations

import argparse
import json
import queue
import re
import socket
import sys
import time
from pathlib import Path

from companion import bus as busmod
from companion.config import ConfigError, load_fleet
from companion.demo import READY_TIMEOUT_S, Child

DEFAULT_SCENARIO = "config/scenarios/fleet16.toml"
DEFAULT_CONFIG = "config/fleet16.toml"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _free_base(count: int) -> int:
    """A base port with base + 10 i free for i < count (the emulator's port convention)."""
    for _ in range(200):
        base = _free_port()
        if base + 10 * count > 65000:
            continue
        try:
            for i in range(count):
                with socket.socket() as s:
                    s.bind(("127.0.0.1", base + 10 * i))
            return base
        except OSError:
            continue
    raise RuntimeError("no free port range for the emulator")


def rewrite_config(text: str, cfg, base: int, listen: str) -> str:
    """The fleet config with fish i on ``base + 10 (i - 1)``, Zenoh on ``listen``, the chart made absolute."""
    ids = iter([f.id for f in cfg.fish])
    text = re.sub(r'(?m)^connection\s*=\s*".*"', lambda m: f'connection = "tcp:127.0.0.1:{base + 10 * (next(ids) - 1)}"',
                  text)
    text = re.sub(r"(?m)^listen\s*=.*$", f'listen = ["{listen}"]', text)
    if cfg.chart is not None:
        text = re.sub(r'(?m)^chart\s*=.*$', f'chart = "{cfg.chart.resolve()}"', text)
    return text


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


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m companion.bench_fleet", description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default=DEFAULT_SCENARIO)
    ap.add_argument("--config", default=DEFAULT_CONFIG)
    ap.add_argument("--speedup", type=float, default=6.0, help="emulator speedup (default 6)")
    ap.add_argument("--timeout", type=float, default=600.0, help="wall seconds before giving up (default 600)")
    ap.add_argument("--out", default="bench-fleet-out", help="output directory (default bench-fleet-out/)")
    args = ap.parse_args(argv)
    try:
        cfg = load_fleet(args.config)
    except ConfigError as exc:
        print(f"bench_fleet: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    base, listen = _free_base(max(f.id for f in cfg.fish) + 1), f"tcp/127.0.0.1:{_free_port()}"
    fleet_path = out / "fleet.toml"
    fleet_path.write_text(rewrite_config(Path(args.config).read_text(), cfg, base, listen))
    children: list[Child] = []
    try:
        return _run(cfg, args, out, fleet_path, base, listen, children)
    except RuntimeError as exc:
        print(f"bench_fleet: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("bench_fleet: interrupted", file=sys.stderr)
        return 1
    finally:
        for c in reversed(children):
            c.stop()


def _run(cfg, args, out: Path, fleet_path: Path, base: int, listen: str, children: list) -> int:
    import zenoh

    py = sys.executable
    sitl = Child("emulator", [py, "-m", "sitl", "--scenario", args.scenario, "--speedup", str(args.speedup),
                              "--base-port", str(base), "--summary", str(out / "sitl-summary.json"),
                              "--log", str(out / "sitl-log.jsonl")], out / "sitl.log")
    children.append(sitl)
    sitl.wait_for("shoal-sitl ready", READY_TIMEOUT_S)
    comp = Child("companion", [py, "-m", "companion", "--config", str(fleet_path)], out / "companion.log")
    children.append(comp)
    comp.wait_for("companion ready", READY_TIMEOUT_S)
    goals = {f.id: f.goal for f in cfg.fish}
    plans: list[dict] = []
    latest: dict[int, dict] = {}
    conf = busmod.zenoh_config("peer", (), [listen])
    conf.insert_json5("listen/endpoints", "[]")
    t0 = time.monotonic()
    with zenoh.open(conf) as session:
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
            if any(c.popen.poll() is not None for c in children):
                raise RuntimeError(f"a child process exited early; see {out}/sitl.log and {out}/companion.log")
            if all(latest.get(f, {}).get("status") == "reached" for f in goals):
                break
        b.close()
    wall_s = time.monotonic() - t0
    for c in reversed(children):
        c.stop()
    with open(out / "plans.jsonl", "w", encoding="utf-8") as f:
        f.writelines(json.dumps(p) + "\n" for p in plans)
    return _report(out, goals, plans, latest, wall_s, args.speedup)


def _report(out: Path, goals, plans, latest, wall_s: float, speedup: float) -> int:
    summary_path = out / "sitl-summary.json"
    if not summary_path.exists():
        print(f"bench_fleet: the emulator wrote no summary ({summary_path})", file=sys.stderr)
        return 1
    truth = json.loads(summary_path.read_text())
    done = computed(plans)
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
        "fish": len(goals), "speedup": speedup, "wall_s": round(wall_s, 1), "sim_time_s": truth["sim_time_s"],
        "collisions": truth["collisions"], "all_arrived": all(v["arrived"] for v in per_fish.values()),
        "plans_heard": len(plans), "plans_computed": len(done),
        "planning_s_total": round(sum(v["planning_s"] for v in per_fish.values()), 3),
        "replans_total": sum(v["replans"] or 0 for v in per_fish.values()), "per_fish": per_fish,
    }
    (out / "bench-fleet.json").write_text(json.dumps(report, indent=1) + "\n")
    print(f"bench_fleet: {report['fish']} fish, speedup {speedup:g}: {report['wall_s']:.0f} s wall, "
          f"{report['sim_time_s']:.0f} s simulated, {report['collisions']} collisions, "
          f"all arrived: {'yes' if report['all_arrived'] else 'NO'}")
    print(f"  plans heard {report['plans_heard']}, computed {report['plans_computed']}, "
          f"total planning time {report['planning_s_total']:.3f} s, replans {report['replans_total']}")
    print(f"{'fish':>4} {'arrived':>7} {'final':>9} {'coll':>4} {'computed':>8} {'retimed':>7} {'replans':>7} "
          f"{'plan(ms)':>8} {'swum(m)':>7}")
    for fid, v in per_fish.items():
        print(f"{fid:>4} {'yes' if v['arrived'] else 'NO':>7} {str(v['final_cell']):>9} {v['collisions']!s:>4} "
              f"{v['plans_computed']:>8} {v['retimed']:>7} {v['replans']!s:>7} {v['planning_s'] * 1e3:>8.1f} "
              f"{v['distance_m'] or float('nan'):>7.1f}")
    print(f"wrote {out}/bench-fleet.json, {out}/plans.jsonl")
    return 0 if report["all_arrived"] and report["collisions"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
