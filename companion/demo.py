"""`shoal demo`: emulator + companion + monitor on the paper's map, end to end, on one machine.

Starts ``shoal sitl`` (the scenario at a speedup) and ``shoal companion`` (all
fish) as child processes, watches the fleet over Zenoh like a monitor, shows a
status line per fish, and ends when every fish has reached its goal or at
``--timeout``. Then it stops the children (also on Ctrl-C and on failure),
prints a summary table from the emulator's ground truth, and writes under
``--out``: ``trajectories.png``, ``sitl-log.jsonl``, ``sitl-summary.json``,
``plans.jsonl`` (every plan heard on the bus), ``companion.log``, ``sitl.log``,
``fleet.mcap`` (what ``shoal monitor --mcap`` recorded: the Foxglove topics of
`companion.foxglove`), ``truth.mcap`` (the emulator's ground truth, ``shoal
sitl --mcap``) and ``monitor.log``.

Exit code 0 only if every fish arrived (emulator's final cell = goal) with zero collisions.
"""

from __future__ import annotations

import argparse
import json
import queue
import signal
import sys
import time
from pathlib import Path

import numpy as np

from companion import bus as busmod
from companion.config import ConfigError, load_fleet
from companion.fleetview import rejected_count
from companion.grid import path_length
from companion.launch import Launch

# After every fish has arrived, the demo waits (at most this long, wall seconds) for a pose of each
# one at rest at its goal, so that the monitor's recording ends with the fish where they stopped.
SETTLE_S = 3.0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="shoal demo", description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="config/scenarios/paper30.toml")
    ap.add_argument("--config", default="config/fleet.toml")
    ap.add_argument("--timeout", type=float, default=300.0, help="wall seconds before giving up (default 300)")
    ap.add_argument("--speedup", type=float, default=4.0, help="emulator speedup (default 4)")
    ap.add_argument("--out", default="demo-out", help="output directory (default demo-out/)")
    ap.add_argument("--base-port", type=int, default=5760,
                    help="the emulator's fish 1 port, as the config's connections expect (default 5760)")
    args = ap.parse_args(argv)
    try:
        from sitl.scenario import load_scenario

        cfg = load_fleet(args.config)
        scenario = load_scenario(args.scenario)
        bad = cfg.grid.agrees_with(scenario.grid)
        if bad:
            raise ConfigError(f"{args.config} and {args.scenario} disagree on grid {', '.join(bad)}")
    except (ConfigError, ValueError) as exc:
        print(f"shoal demo: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    interrupted = []
    signal.signal(signal.SIGTERM, lambda *_: interrupted.append(1))
    try:
        with Launch() as procs:
            return _run(cfg, scenario, args, out, procs, interrupted)
    except KeyboardInterrupt:
        print("\nshoal demo: interrupted", file=sys.stderr)
        return 1
    except RuntimeError as exc:
        print(f"shoal demo: {exc}", file=sys.stderr)
        return 1


def _run(cfg, scenario, args, out: Path, procs: Launch, interrupted: list) -> int:
    import zenoh

    procs.emulator(args.scenario, speedup=args.speedup, base_port=args.base_port, truth_log=out / "sitl-log.jsonl",
                   summary=out / "sitl-summary.json", log_path=out / "sitl.log", mcap=out / "truth.mcap")
    procs.companion(args.config, log_path=out / "companion.log")
    procs.monitor(args.config, mcap=out / "fleet.mcap", log_path=out / "monitor.log")
    endpoints = list(cfg.zenoh.listen or cfg.zenoh.connect)
    conf = busmod.zenoh_config("peer", (), endpoints, None)
    goals = {f.id: f.goal for f in cfg.fish}
    t0 = time.monotonic()
    with zenoh.open(conf) as session, open(out / "plans.jsonl", "w", encoding="utf-8") as plans_file:
        b = busmod.Bus(session, cfg.fleet, cfg.zenoh.fleet_key)
        latest: dict[int, dict] = {}
        first: dict[int, dict] = {}
        statuses: dict[int, dict] = {}  # the latest status payload of each fish
        settle_by, rested = None, set()
        while time.monotonic() - t0 < args.timeout and not interrupted:
            _drain(b, latest, first, statuses, plans_file, rested)
            if procs.exited():
                raise RuntimeError(f"a child process exited early; see {out}/sitl.log, {out}/companion.log "
                                   f"and {out}/monitor.log")
            _progress(goals, latest, statuses, time.monotonic() - t0)
            if settle_by is None and all(latest.get(f, {}).get("status") == "reached" for f in goals):
                settle_by = time.monotonic() + SETTLE_S
            if settle_by is not None and (time.monotonic() >= settle_by or rested >= set(goals)):
                break
        b.close()
    sys.stderr.write("\n")
    elapsed = time.monotonic() - t0
    procs.stop()  # the emulator writes its summary as it stops
    return _report(cfg, scenario, out, goals, latest, first, statuses, elapsed)


def _drain(b, latest, first, statuses, plans_file, rested: set) -> None:
    try:
        msg = b.inbox.get(timeout=0.25)
    except queue.Empty:
        return
    while True:
        if msg.topic == "plan" and (msg.fish not in latest or msg.data["seq"] > latest[msg.fish]["seq"]):
            plans_file.write(json.dumps(msg.data) + "\n")  # each plan once (companions repeat the latest)
            plans_file.flush()
            latest[msg.fish] = msg.data
            if msg.data["status"] == "planned":
                first.setdefault(msg.fish, msg.data)
        elif msg.topic == "status":
            statuses[msg.fish] = msg.data
        elif msg.topic == "pose" and msg.data.get("state") == "reached":
            rested.add(msg.fish)
        try:
            msg = b.inbox.get_nowait()
        except queue.Empty:
            return


_last_line = [""]


def _progress(goals, latest, statuses, elapsed: float) -> None:
    """One status line per fish state change (redrawn in place on a terminal)."""
    parts = []
    for fid in sorted(goals):
        p = latest.get(fid)
        state = statuses.get(fid, {}).get("state", "starting")
        parts.append(f"fish {fid}: {state}" + (f" ({p['replans']} replans)" if p else ""))
    line = " | ".join(parts)
    if line == _last_line[0]:
        return
    _last_line[0] = line
    if sys.stderr.isatty():
        sys.stderr.write(f"\r\x1b[K[{elapsed:5.0f} s] {line}")
    else:
        sys.stderr.write(f"[{elapsed:5.0f} s] {line}\n")
    sys.stderr.flush()


def _report(cfg, scenario, out: Path, goals, latest, first, statuses, elapsed: float) -> int:
    from companion.fleetplot import plot_demo, read_recording, tracks_from_log

    summary_path = out / "sitl-summary.json"
    if not summary_path.exists():
        print(f"shoal demo: the emulator wrote no summary ({summary_path})", file=sys.stderr)
        return 1
    summary = json.loads(summary_path.read_text())
    ok = summary.get("collisions", 1) == 0
    print(f"\nshoal demo: {elapsed:.0f} s wall, {summary['sim_time_s']:.0f} s simulated, "
          f"{summary['collisions']} collisions")
    print(f"{'fish':>4} {'arrived':>8} {'final':>8} {'sim t(s)':>9} {'swum(m)':>8} {'planned(m)':>11} "
          f"{'replans':>8} {'collisions':>10} {'rejected':>8}")
    for fid in sorted(goals):
        s = summary["fish"].get(str(fid), {})
        arrived = tuple(s.get("final_cell", ())) == tuple(goals[fid])
        ok &= arrived and s.get("collisions", 1) == 0
        p0 = first.get(fid)
        planned = path_length([(w["row"], w["col"]) for w in p0["waypoints"]]) * cfg.grid.cell_m if p0 else float("nan")
        t_arr = latest.get(fid, {}).get("stamp", float("nan")) - (p0["stamp"] if p0 else float("nan"))
        replans = latest.get(fid, {}).get("replans", 0)
        print(f"{fid:>4} {'yes' if arrived else 'NO':>8} {str(s.get('final_cell')):>8} {t_arr:>9.1f} "
              f"{s.get('distance_m', float('nan')):>8.1f} {planned:>11.1f} {replans:>8} {s.get('collisions', '?'):>10} "
              f"{_or_dash(rejected_count(statuses.get(fid))):>8}")
    png = plot_demo(
        scenario.chart, scenario.uncharted,
        [list(m.cells) for m in scenario.moving], tracks_from_log(out / "sitl-log.jsonl", cfg.grid.cell_m),
        {f.id: f.start for f in scenario.fish}, goals, out / "trajectories.png",
        f"shoal demo: {len(goals)} fish on {cfg.grid.rows} x {cfg.grid.cols}, adaptive ACO",
    )
    tracks, plans, occ = read_recording(out / "fleet.mcap", cfg.grid)
    charted = occ == 1 if occ is not None else scenario.chart
    found = occ == 2 if occ is not None else np.zeros_like(scenario.chart)
    recorded = plot_demo(charted, found, [], tracks, {f: t[0] for f, t in tracks.items() if t}, goals,
                         out / "fleet-tracks.png", "fleet.mcap as recorded by shoal monitor: poses, last plans, chart",
                         plans)
    print(f"wrote {png}, {recorded}, {out}/fleet.mcap, {out}/truth.mcap, {out}/plans.jsonl, {out}/sitl-log.jsonl, "
          f"{summary_path}")
    print("demo OK: every fish arrived, no collisions" if ok else "demo FAILED: see the table above")
    return 0 if ok else 1


def _or_dash(n: int | None) -> str:
    return "-" if n is None else str(n)


if __name__ == "__main__":
    sys.exit(main())
