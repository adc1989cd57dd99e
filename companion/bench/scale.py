"""The ``scale`` benchmark: 64 and 48 fish in real time with one companion process, three runs each.

Each run is the ``fleet`` benchmark (`companion.bench.fleet`, in a child
process) on a ring: ``config/scenarios/ring64.toml`` with ``config/ring64.toml``
(64 x 64) and ``config/scenarios/ring48.toml`` with ``config/ring48.toml``
(48 x 48), every fish swimming to the antipodal point, so every route crosses
the middle, past uncharted rocks there; the emulator at speedup 1, plans in the
compact encoding. A run of 64 fish takes about five minutes, of 48 about three;
runs of the same code differ widely on a loaded two-core machine, so one run
proves little.

Per run: collisions (the emulator's summary), whether every fish arrived, the
planner's time per computed plan (median, p95, max), replans per fish (median,
max), the closest approach of two fish, and the bus bytes per second per fish
(JSON topics, thin link). The target: every fish arrives with zero collisions
in every run.

A run that misses the target keeps its files (the companion's and the
emulator's logs, the summary, the plans) in ``scale-<ring>-run<n>`` next to
the report. ``shoal bench --only scale`` runs it (``--quick``: one run of each).
"""

from __future__ import annotations

import json
import shutil
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from companion.bench.core import Benchmark, BenchOptions, BenchOutput, Progress, Table, Target, nearest_rank
from companion.bench.fleet import computed

RINGS = (("ring64", 64), ("ring48", 48))
RUNS = 3
TARGET = "every fish arrives, 0 collisions, in every run"


def scale_work(opts: BenchOptions) -> int:
    return len(RINGS) * _runs(opts)


def _runs(opts: BenchOptions) -> int:
    return 1 if opts.quick else RUNS


def run_scale(opts: BenchOptions, progress: Progress) -> BenchOutput:
    table = Table("scale", "Rings of 64 and 48 fish, speedup 1, one companion process, compact plans",
                  ["fish", "run", "arrived", "collisions", "planning per plan, median / p95 / max (ms)",
                   "replans per fish, median / max", "closest approach (m)", "JSON (B/s per fish)",
                   "thin link (B/s per fish)", "wall (s)"])
    targets = []
    for name, fish in RINGS:
        results = []
        for run in range(1, _runs(opts) + 1):
            progress.step(f"{fish} fish, run {run} of {_runs(opts)} (~{5 if fish > 48 else 3} min)", n=0)
            keep = None if opts.out is None else opts.out / f"scale-{name}-run{run}"
            report, plans, error, kept = _one_run(name, keep)
            progress.step(n=1)
            results.append(_met(report))
            table.rows.append([fish, run] + (_row(report, plans) if report is not None else [error] + [""] * 7))
            if kept:
                table.notes.append(f"{fish} fish, run {run}: {kept}.")
        passed = sum(results)
        targets.append(Target(f"scale: {fish} fish at speedup 1, one companion process", TARGET,
                              f"{passed} of {len(results)} runs", passed == len(results)))
    table.notes.append("config/scenarios/ring64.toml with config/ring64.toml and ring48 alike, "
                       "`python -m companion.bench.fleet --speedup 1 --plan-encoding compact`; collisions "
                       "from the emulator's summary; planning is the planner's time of each computed plan "
                       "(re-timed plans are not planned again).")
    return BenchOutput([table], targets)


def _one_run(name: str, keep: Path | None) -> tuple[dict | None, list[dict], str, str]:
    """One ring run: its report, its plans, why it failed to run ("" if it ran), and where its files
    were kept ("" unless it missed the target: the companion's and the emulator's logs are the
    only account of what went wrong)."""
    with tempfile.TemporaryDirectory(prefix=f"shoal-bench-{name}-") as tmp:
        proc = subprocess.run([sys.executable, "-m", "companion.bench.fleet", "--scenario",
                               f"config/scenarios/{name}.toml", "--config", f"config/{name}.toml", "--speedup", "1",
                               "--plan-encoding", "compact", "--out", tmp], capture_output=True, text=True, check=False)
        path, plans_path = Path(tmp) / "bench-fleet.json", Path(tmp) / "plans.jsonl"
        report = json.loads(path.read_text()) if path.exists() else None
        kept = ""
        if keep is not None and not _met(report):
            kept = _keep(Path(tmp), proc, keep)
        if report is None:
            tail = " ".join((proc.stderr or proc.stdout).strip().splitlines()[-2:])
            return None, [], f"run failed (exit {proc.returncode}): {tail}", kept
        plans = [json.loads(line) for line in plans_path.open(encoding="utf-8")] if plans_path.exists() else []
        return report, plans, "", kept


def _met(report: dict | None) -> bool:
    """Whether a run met the target: it ran, every fish arrived, no collision."""
    return report is not None and report["all_arrived"] and report["collisions"] == 0


def _keep(tmp: Path, proc: subprocess.CompletedProcess, keep: Path) -> str:
    """Copy a run's files and its output to ``keep``; what the page says about them."""
    try:
        if keep.exists():
            shutil.rmtree(keep)
        shutil.copytree(tmp, keep)
        (keep / "output.txt").write_text(proc.stdout + proc.stderr, encoding="utf-8")
    except OSError as exc:
        return f"its files could not be kept in {keep} ({exc.strerror or exc})"
    return f"its files (companion and emulator logs, summary, plans) are kept in {keep}"


def _row(report: dict, plans: list[dict]) -> list:
    ms = sorted(p["planner"]["elapsed_s"] * 1e3 for p in computed(plans) if p["planner"].get("elapsed_s") is not None)
    replans = [v["replans"] or 0 for v in report["per_fish"].values()]
    arrived = sum(v["arrived"] for v in report["per_fish"].values())
    closest = (report.get("closest_approach") or {}).get("distance_m")
    bus = report.get("bus") or {}
    thin = bus.get("thin_B_per_s_per_fish")
    return [f"{arrived}/{len(replans)}", report["collisions"],
            f"{statistics.median(ms):.0f} / {nearest_rank(ms, 95):.0f} / {ms[-1]:.0f}" if ms else "-",
            f"{statistics.median(replans):g} / {max(replans)}", "-" if closest is None else f"{closest:.2f}",
            f"{bus.get('json_B_per_s_per_fish', float('nan')):.0f}", "-" if thin is None else f"{thin:.0f}",
            f"{report['wall_s']:.0f}"]


BENCHMARK = Benchmark("scale", "64 and 48 fish in real time, one companion process: collisions, planning, replans",
                      scale_work, run_scale)
