"""The ``upload`` benchmark: a 20-item mission upload on loopback, clean and under 30 % loss each way.

Starts the emulator (``python -m sitl``) on a free loopback port, once with a
clean link (``config/scenarios/open10.toml``) and once with a link losing 30 %
of the messages each way (``tests/data/link_loss30.toml``), connects a
`VehicleLink`, waits for a valid position and uploads a 20-waypoint mission
(plus the home placeholder at seq 0: 21 MISSION_ITEM_INTs) ``runs`` times.
The upload time is `UploadResult.elapsed_s`: from MISSION_COUNT sent to
MISSION_ACK received, on the caller's thread.

Run it with ``shoal bench upload [--runs 50 --loss-runs 10 --json]`` (or
``python -m companion.bench.upload``), or against a running vehicle with
``--connect tcp:HOST:PORT``. The target: <= 100 ms on loopback, and every
upload completes under 30 % loss (`upload_targets`).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import statistics
import sys
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path

from companion.bench.core import ROOT, TARGETS, Benchmark, BenchOptions, BenchOutput, Progress, Table, Target, nearest_rank
from companion.grid import GridSpec
from companion.launch import Launch, free_port
from companion.mavlink.link import VehicleLink
from companion.mavlink.mission import MissionItem, waypoint_items

log = logging.getLogger(__name__)

CLEAN_SCENARIO = ROOT / "config" / "scenarios" / "open10.toml"
LOSSY_SCENARIO = ROOT / "tests" / "data" / "link_loss30.toml"
GRID = GridSpec(rows=10, cols=10, cell_m=1.0, origin_lat=33.8103, origin_lon=-118.3939)
WAYPOINTS = 20
TARGET_MS = 100.0
POSITION_TIMEOUT_S = 60.0
UPLOAD_TIMEOUT_S = 60.0


@dataclass(frozen=True)
class UploadStats:
    """Upload times of one series; ``completed`` of ``runs`` were accepted."""

    scenario: str
    items: int
    runs: int
    completed: int
    median_ms: float
    p95_ms: float
    max_ms: float
    mean_resends: float

    def describe(self) -> str:
        return (
            f"{self.completed}/{self.runs} accepted, median {self.median_ms:.1f} ms, "
            f"p95 {self.p95_ms:.1f} ms, max {self.max_ms:.1f} ms, {self.mean_resends:.1f} resends/upload"
        )


def bench_items(home: tuple[float, float]) -> list[MissionItem]:
    """A home placeholder and `WAYPOINTS` cell centres of the open 10 x 10 water."""
    cells = [(1 + i % 8, 1 + 3 * (i // 8)) for i in range(WAYPOINTS)]
    return waypoint_items([GRID.cell_latlon(c) for c in cells], home, depth_m=2.0)


def measure(connection: str, runs: int, scenario: str = "") -> UploadStats:
    """Upload the benchmark mission ``runs`` times over ``connection`` (vehicle sysid 1)."""
    with VehicleLink(connection, sysid=1, name="bench fish") as link:
        state = link.wait_position(POSITION_TIMEOUT_S)
        items = bench_items((state.home.lat, state.home.lon))
        link.check_upload(link.upload_mission(items, UPLOAD_TIMEOUT_S))  # warm-up, untimed
        results = [link.upload_mission(items, UPLOAD_TIMEOUT_S) for _ in range(runs)]
    ok_ms = [r.elapsed_s * 1000.0 for r in results if r.ok] or [float("nan")]
    return UploadStats(
        scenario=scenario or connection, items=len(items), runs=runs,
        completed=sum(r.ok for r in results), median_ms=statistics.median(ok_ms), p95_ms=nearest_rank(ok_ms, 95),
        max_ms=max(ok_ms), mean_resends=statistics.fmean(r.retries for r in results),
    )  # fmt: skip


@contextlib.contextmanager
def emulator(scenario: Path) -> Iterator[str]:
    """Run ``python -m sitl`` for ``scenario`` on a free port; yield fish 1's connection string."""
    port = free_port()
    with Launch(cwd=ROOT) as procs:
        procs.emulator(scenario, base_port=port)
        yield f"tcp:127.0.0.1:{port}"


def run_bench(runs: int = 50, loss_runs: int = 10) -> tuple[UploadStats, UploadStats]:
    """The clean-loopback and the 30 %-loss series, each against its own emulator."""
    with emulator(CLEAN_SCENARIO) as conn:
        clean = measure(conn, runs, "loopback, no loss")
    with emulator(LOSSY_SCENARIO) as conn:
        lossy = measure(conn, loss_runs, "loopback, 30 % loss each way")
    return clean, lossy


def upload_targets(clean: UploadStats, lossy: UploadStats) -> list[Target]:
    """The upload row of the targets, as ``shoal bench`` reports it."""
    measured = f"median {clean.median_ms:.1f} ms, p95 {clean.p95_ms:.1f} ms ({clean.runs} runs, {clean.items} items); " \
               f"30 % loss: {lossy.completed}/{lossy.runs} accepted, median {lossy.median_ms / 1000:.1f} s"  # fmt: skip
    passed = clean.completed == clean.runs and clean.median_ms <= TARGET_MS and lossy.completed == lossy.runs
    what, target = TARGETS[8]
    return [Target(what, target, measured, passed)]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="shoal bench upload", description=__doc__.split("\n")[0])
    p.add_argument("--runs", type=int, default=50, help="timed uploads on the clean link (default 50)")
    p.add_argument("--loss-runs", type=int, default=10, help="uploads under 30 %% loss (default 10)")
    p.add_argument("--connect", help="measure against this connection instead of starting the emulator")
    p.add_argument("--json", action="store_true", help="print the figures as JSON")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    if args.connect:
        series = [measure(args.connect, args.runs)]
    else:
        series = list(run_bench(args.runs, args.loss_runs))
    if args.json:
        print(json.dumps([asdict(s) for s in series], indent=2))
    else:
        for s in series:
            print(f"{s.scenario}: {s.items} items, {s.describe()}")
        if len(series) == 2:
            for t in upload_targets(*series):
                print(f"{t.what} (target {t.target}): {'PASS' if t.passed else 'MISS'}")
    return 0 if all(s.completed == s.runs for s in series) else 1



def upload_work(opts: BenchOptions) -> int:
    return 2


def run_upload(opts: BenchOptions, progress: Progress) -> BenchOutput:
    runs, loss_runs = (20, 2) if opts.quick else (50, 10)
    progress.step("20-item upload: clean and 30 % loss", n=0)
    clean, lossy = run_bench(runs, loss_runs)
    progress.step(n=2)
    table = Table("mission_upload", "20-item mission upload (loopback, emulator)",
                  ["link", "items", "accepted", "median (ms)", "p95 (ms)", "max (ms)", "resends / upload"])
    for s in (clean, lossy):
        table.rows.append([s.scenario, s.items, f"{s.completed}/{s.runs}", f"{s.median_ms:.1f}", f"{s.p95_ms:.1f}",
                           f"{s.max_ms:.1f}", f"{s.mean_resends:.1f}"])
    table.notes.append("`UploadResult.elapsed_s`: MISSION_COUNT sent -> MISSION_ACK received; "
                       "one untimed warm-up upload per series (companion.bench.upload).")
    return BenchOutput([table], upload_targets(clean, lossy))


BENCHMARK = Benchmark("upload", "20-item mission upload on loopback, clean and under 30 % loss",
                      upload_work, run_upload, main)


if __name__ == "__main__":
    sys.exit(main())
