"""The ``moving`` benchmark: one fish against a shuttle across its route, at every phase.

The scenario of ``tests/test_companion_e2e.py``'s moving-obstacle test: open
water 12 x 12, fish 1 from (5, 1) to (5, 10) along row 5, and a shuttle
between (2, 6) and (8, 6) at 0.3 m/s (a 40 s loop) that the chart does not
have. The shuttle's position when the fish sets off decides the encounter, so
run k starts the shuttle k / runs of the way round its loop (its loop of cells
rotated, the same track): the runs sample the phases evenly instead of by the
luck of start-up times. Each run starts the emulator and the companion as
processes, waits for the fish to reach its goal (or ``--timeout``), and
reports from the emulator's summary: collisions, arrival, distance swum; from
the companion's log: replans, stops, and whether it saw the shuttle move.

Writes ``bench-moving.json`` and each run's logs under ``--out``. Exit code 0
only if every run arrived with zero collisions. Not part of the test suite
(about 10 s of wall time per run). Run it on its own with ``shoal bench
moving [--runs 12 --speedup 4 --timeout 60 --out DIR]`` (or ``python -m
companion.bench.moving``); ``shoal bench`` runs 4 phases of it.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from companion.bench.core import Benchmark, BenchOptions, BenchOutput, Progress, Table
from companion.launch import Launch, LaunchError, fleet_toml, free_base, free_port, scenario_toml

SHUTTLE = [(r, 6) for r in range(2, 9)] + [(r, 6) for r in range(7, 2, -1)]  # 12 points, a cell apart
SHUTTLE_SPEED_MPS = 0.3
START, GOAL = (5, 1), (5, 10)
ROWS = COLS = 12


def scenario_text(phase: int) -> str:
    """The scenario with the shuttle starting ``phase`` points (of 12) round its loop."""
    loop = SHUTTLE[phase:] + SHUTTLE[:phase]
    cells = ", ".join(f"[{r}, {c}]" for r, c in loop)
    moving = f"\n[[moving]]\ncells = [{cells}]\nspeed_mps = {SHUTTLE_SPEED_MPS}\n"
    return scenario_toml(ROWS, COLS, [(1, START, 90.0)], moving)


def fleet_text(base: int, listen: str) -> str:
    return fleet_toml(f"moving{base}", ROWS, COLS, [(1, GOAL)], base, listen)


def run_once(out: Path, phase: int, speedup: float, timeout_s: float) -> dict:
    """One encounter: emulator and companion as processes; the emulator's summary and the companion's log."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "scenario.toml").write_text(scenario_text(phase))
    base = free_base(2)
    (out / "fleet.toml").write_text(fleet_text(base, f"tcp/127.0.0.1:{free_port()}"))
    t0 = time.monotonic()
    with Launch() as procs:
        procs.emulator(out / "scenario.toml", speedup=speedup, base_port=base, summary=out / "sitl-summary.json",
                       truth_log=out / "sitl-log.jsonl", log_path=out / "sitl.log")
        comp = procs.companion(out / "fleet.toml", log_path=out / "companion.log")
        try:
            comp.wait_for("fish 1: reached", timeout_s)
            reached = True
        except LaunchError:
            reached = False
    wall_s = time.monotonic() - t0
    truth = json.loads((out / "sitl-summary.json").read_text())
    log = comp.output()
    fish = truth["fish"]["1"]
    return {
        "phase_s": round(phase / SHUTTLE_SPEED_MPS, 1),  # the loop's points are a 1 m cell apart
        "collisions": truth["collisions"], "arrived": reached and tuple(fish["final_cell"]) == GOAL,
        "final_cell": fish["final_cell"], "distance_m": fish["distance_m"],
        "replans": log.count("fish 1: replan:") - log.count("fish 1: replan: start"),
        "stops": log.count("fish 1: stopped:"), "got_away": log.count("heading for the fish"),
        "saw_it_move": "moving obstacle near" in log, "wall_s": round(wall_s, 1),
    }


def phase_of(k: int, runs: int) -> int:
    """The shuttle's starting point (of 12) for run ``k`` of ``runs``: the phases spread evenly."""
    return round(k * len(SHUTTLE) / runs) % len(SHUTTLE)


def run_series(out: Path, runs: int, speedup: float, timeout_s: float, say=print) -> list[dict]:
    results = []
    for k in range(runs):
        phase = phase_of(k, runs)
        r = run_once(out / f"run-{k}", phase, speedup, timeout_s)
        results.append(r)
        say(f"run {k}: shuttle phase {r['phase_s']:4.1f} s, {r['collisions']} collisions, "
            f"arrived {'yes' if r['arrived'] else 'NO'}, swum {r['distance_m']:.1f} m, {r['replans']} replans, "
            f"{r['stops']} stops, saw it move: {'yes' if r['saw_it_move'] else 'no'}")
    return results


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="shoal bench moving", description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=12, help="phases of the shuttle, evenly spread (default 12)")
    ap.add_argument("--speedup", type=float, default=4.0, help="emulator speedup (default 4)")
    ap.add_argument("--timeout", type=float, default=60.0, help="wall seconds per run to arrive (default 60)")
    ap.add_argument("--out", default="bench-moving-out", help="output directory (default bench-moving-out/)")
    args = ap.parse_args(argv)
    if args.runs < 1:
        ap.error(f"--runs must be at least 1, not {args.runs}")
    out = Path(args.out)
    try:
        results = run_series(out, args.runs, args.speedup, args.timeout)
    except (RuntimeError, OSError) as exc:
        print(f"bench_moving: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("bench_moving: interrupted", file=sys.stderr)
        return 1
    hit = sum(1 for r in results if r["collisions"])
    arrived = sum(r["arrived"] for r in results)
    (out / "bench-moving.json").write_text(json.dumps({"speedup": args.speedup, "runs": results}, indent=1) + "\n")
    print(f"bench_moving: {len(results)} runs at speedup {args.speedup:g}: {hit} with a collision, "
          f"{arrived} arrived; wrote {out}/bench-moving.json")
    return 0 if hit == 0 and arrived == len(results) else 1


BENCH_RUNS = 4


def moving_work(opts: BenchOptions) -> int:
    return BENCH_RUNS


def run_moving(opts: BenchOptions, progress: Progress) -> BenchOutput:
    """`shoal bench`'s ``moving``: `BENCH_RUNS` phases at speedup 4."""
    table = Table("moving", "One fish and a shuttle across its route (emulator at speedup 4), one run per phase",
                  ["shuttle phase (s)", "collisions", "arrived", "swum (m)", "replans", "stops",
                   "saw it move"])
    with tempfile.TemporaryDirectory(prefix="shoal-bench-moving-") as tmp:
        for k in range(BENCH_RUNS):
            phase = phase_of(k, BENCH_RUNS)
            progress.step(f"shuttle phase {k + 1}/{BENCH_RUNS}", n=0)
            try:
                r = run_once(Path(tmp) / f"run-{k}", phase, 4.0, 60.0)
            except (RuntimeError, OSError, subprocess.SubprocessError) as exc:
                table.notes.append(f"phase {k}: run failed: {exc}")
                progress.step(n=1)
                continue
            progress.step(n=1)
            table.rows.append([r["phase_s"], r["collisions"], "yes" if r["arrived"] else "NO", f"{r['distance_m']:.1f}",
                               r["replans"], r["stops"], "yes" if r["saw_it_move"] else "no"])
    table.notes.append("shoal bench moving --runs 4; the straight route is 9 m; collisions from the "
                       "emulator's summary.")
    return BenchOutput([table], [])


BENCHMARK = Benchmark("moving", "one fish and a shuttle across its route, the shuttle's phases spread evenly",
                      moving_work, run_moving, main)


if __name__ == "__main__":
    sys.exit(main())
