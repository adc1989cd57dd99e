"""The ``replan`` benchmark: obstacle report -> new mission accepted, emulator and companion end to end.

Each episode starts the emulator (``python -m sitl`` at `SPEEDUP`) and the
companion (``python -m companion``) as real processes on free loopback ports
(`companion.launch`), on a 12 x 16 open water where an
uncharted wall (column 9, rows 0..7) stands across the fish's straight route
from (2, 1) to (2, 14). The sonar finds the wall piece by piece, so one
episode gives several replans. From the companion's own log (wall-clock
timestamps, 1 ms resolution) each sample is the time from the
``sonar: obstacle cells added`` line that triggered a replan (see `_trigger`:
the earliest one since the previous replan that holds the cell the replan
names, else the earliest with a neighbour of it)
to the ``uploaded N items`` line of that replan (MISSION_ACK accepted). It
includes the replan debounce (``replan_debounce_s``, 0.1 s by default), the
planning and the upload; it excludes the time an OBSTACLE_DISTANCE waits in
the link's queue before the agent's next tick (up to ``TICK_S`` = 50 ms) and
the mission start that follows the upload.
"""

from __future__ import annotations

import datetime as _dt
import json
import re
import statistics
import tempfile
from dataclasses import dataclass
from pathlib import Path

from companion.bench.core import TARGETS, Benchmark, BenchOptions, BenchOutput, Progress, Table, Target, nearest_rank
from companion.launch import Launch, LaunchError, fleet_toml, free_port, scenario_toml

SPEEDUP = 8.0
EPISODES, QUICK_EPISODES = 10, 3
EPISODE_TIMEOUT_S = 60.0
TARGET_P95_MS = 250.0
ROWS, COLS = 12, 16
START, GOAL = (2, 1), (2, 14)
# an uncharted wall across the straight route: column 9, rows 0..7
SCENARIO = scenario_toml(ROWS, COLS, [(1, START, 90.0)], "\n[[uncharted]]\nrects = [[0, 9, 7, 9]]\n")

_LINE = re.compile(r"^(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3}) \w+ fish 1: (.*)$")


@dataclass(frozen=True)
class Episode:
    """One emulator + companion run: the latency samples (ms) and the emulator's verdict."""

    samples_ms: tuple[float, ...]
    unanswered: int  # obstacle replans with no accepted upload after them
    arrived: bool
    collisions: int


def latencies(lines: list[str]) -> tuple[list[float], int]:
    """(samples in ms, obstacle replans without an upload) from companion log lines.

    >>> log = ["2026-01-01 00:00:00,000 INFO fish 1: sonar: obstacle cells added [[5, 9]]",
    ...        "2026-01-01 00:00:00,050 INFO fish 1: sonar: obstacle cells added [[1, 9]]",
    ...        "2026-01-01 00:00:00,120 INFO fish 1: replan: obstacle at [1, 8] near the path (from [2, 5])",
    ...        "2026-01-01 00:00:00,131 INFO fish 1: uploaded 4 items in 3 ms (0 retries)"]
    >>> latencies(log)
    ([81.0], 0)
    """
    samples, unanswered = [], 0
    adds: list[tuple[float, list]] = []
    trigger: float | None = None
    for line in lines:
        m = _LINE.match(line)
        if not m:
            continue
        t = _dt.datetime.strptime(m[1], "%Y-%m-%d %H:%M:%S,%f").timestamp()
        msg = m[2]
        if msg.startswith("sonar: obstacle cells added "):
            adds.append((t, json.loads(msg.split("added ", 1)[1])))
        elif msg.startswith("replan: "):
            unanswered += trigger is not None
            trigger = None
            hit = re.match(r"replan: obstacle at \[(\d+), (\d+)\]", msg)
            if hit:
                r, c = int(hit[1]), int(hit[2])
                trigger = _trigger(adds, (r, c))
            adds = []
        elif msg.startswith("uploaded ") and trigger is not None:
            samples.append(round((t - trigger) * 1000.0, 3))
            trigger = None
    return samples, unanswered + (trigger is not None)


def _trigger(adds: list[tuple[float, list]], cell: tuple[int, int]) -> float | None:
    """When the sonar update that triggered a replan naming ``cell`` was logged.

    The daemon names the first hit of the first trigger in the debounce window:
    a track cell that is a newly blocked cell or, close ahead, next to one. So
    the earliest update holding ``cell`` itself, else the earliest with a
    neighbour of it (an earlier update next to it that did not trigger would
    make this an overestimate).

    >>> _trigger([(0.0, [[6, 9]]), (0.2, [[7, 9]])], (7, 9)), _trigger([(0.0, [[6, 9]])], (7, 8))
    (0.2, 0.0)
    """
    exact = next((t for t, cells in adds if list(cell) in cells), None)
    if exact is not None:
        return exact
    r, c = cell
    return next((t for t, cells in adds if any(max(abs(r - a), abs(c - b)) <= 1 for a, b in cells)), None)


def run_episode(workdir: Path) -> Episode:
    """Emulator + companion on the wall scenario until the fish reports reached (or the timeout)."""
    workdir.mkdir(parents=True, exist_ok=True)
    port = free_port()
    scenario, fleet, summary = workdir / "scenario.toml", workdir / "fleet.toml", workdir / "summary.json"
    scenario.write_text(SCENARIO)
    fleet.write_text(fleet_toml(f"bench-replan-{port}", ROWS, COLS, [(1, GOAL)], port,
                                f"tcp/127.0.0.1:{free_port()}"))
    with Launch() as procs:
        procs.emulator(scenario, speedup=SPEEDUP, base_port=port, summary=summary, log_path=workdir / "sitl.log")
        comp = procs.companion(fleet, log_path=workdir / "companion.log")
        try:
            comp.wait_for("fish 1: reached", EPISODE_TIMEOUT_S)
        except LaunchError:
            pass  # no error: the verdict is the emulator's summary
    samples, unanswered = latencies(comp.lines)
    truth = json.loads(summary.read_text()) if summary.exists() else {"collisions": -1, "fish": {}}
    arrived = truth["fish"].get("1", {}).get("final_cell") == list(GOAL)
    return Episode(tuple(samples), unanswered, arrived, truth["collisions"])


def replan_work(opts: BenchOptions) -> int:
    return QUICK_EPISODES if opts.quick else EPISODES


def run_replan(opts: BenchOptions, progress: Progress) -> BenchOutput:
    n = replan_work(opts)
    episodes = []
    with tempfile.TemporaryDirectory(prefix="shoal-bench-replan-") as tmp:
        for i in range(n):
            progress.step(f"obstacle -> mission: episode {i + 1}/{n}", n=0)
            episodes.append(run_episode(Path(tmp) / f"episode{i}"))
            progress.step()
    samples = [s for e in episodes for s in e.samples_ms]
    table = Table("replan_latency", "Obstacle report -> new mission accepted (loopback, emulator + companion)",
                  ["episode", "samples", "min (ms)", "median (ms)", "max (ms)", "replans without upload",
                   "fish arrived", "collisions"])
    for i, e in enumerate(episodes, 1):
        s = list(e.samples_ms)
        table.rows.append([i, len(s), f"{min(s):.0f}" if s else "—", f"{statistics.median(s):.0f}" if s else "—",
                           f"{max(s):.0f}" if s else "—", e.unanswered, "yes" if e.arrived else "NO", e.collisions])
    p50, p95 = nearest_rank(samples, 50), nearest_rank(samples, 95)
    table.notes += [
        "Measured from the companion's log: the `sonar: obstacle cells added` line that triggered a replan to the "
        "`uploaded N items` line (MISSION_ACK) of that replan; includes the 0.1 s replan debounce, planning and "
        "upload; excludes up to 50 ms of queueing before the agent's tick and the mission start after the upload.",
        f"Scenario: 12 x 16 open water, uncharted wall at column 9 rows 0..7 across the route (2, 1) -> (2, 14), "
        f"emulator at speedup {SPEEDUP:g}; {len(episodes)} episodes, {len(samples)} samples: "
        f"p50 {p50:.0f} ms, p95 {p95:.0f} ms.",
    ]
    unanswered = sum(e.unanswered for e in episodes)
    what, target = TARGETS[7]
    measured = (f"p50 {p50:.0f} ms, p95 {p95:.0f} ms ({len(samples)} replans, {len(episodes)} episodes; "
                f"sonar log line -> upload accepted, incl. 0.1 s debounce)")
    passed = bool(samples) and p95 <= TARGET_P95_MS and unanswered == 0
    return BenchOutput([table], [Target(what, target, measured, passed)])


BENCHMARK = Benchmark("replan", "obstacle report -> new mission accepted: emulator + companion, uncharted wall",
                      replan_work, run_replan)
