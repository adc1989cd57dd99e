"""Planning in a crowd: the time to plan one route on 64 x 64 with 63 other fish's plans reserved, against 3.

A ring of 64 fish on 64 x 64 (10 % random obstacles), each with a published
straight plan to the antipodal point, timed at 0.8 m/s: every route crosses the
middle, as in ``config/scenarios/ring64.toml``. For each fish in turn (as the
lowest in priority, so that it respects all the others' plans), the companion's
path from the fleet state to a route is timed: ``FleetState.plans_to_respect``,
`reservations_for` and the planner with the paper's parameters
(`companion.agent.planning.plan_route`, fallbacks included). Once with every other
fish's plan in the fleet state and once with only the 3 that come next on the
ring, timed back to back, three times each in alternating order; medians and p95
over the fish of each route's median. A third run reserves every other plan again
with the colony's patience (what ``config/ring64.toml`` sets) and gives what
it costs: when each route reaches its goal, against the full run of the same seed.

    python -m companion.bench.crowd [--fish 64] [--seed 0]

``shoal bench`` runs it with 64 fish (``--only crowd``) and reports the p95 ratio against its
target of 2 x.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from dataclasses import dataclass

import numpy as np

from companion.agent.planning import plan_route
from companion.bench.core import ROOT, Benchmark, BenchOptions, BenchOutput, Progress, Table, Target, nearest_rank
from companion.bus import Plan
from companion.config import PlannerConfig, load_fleet
from companion.fleet import FleetState, commit_until
from companion.grid import GridSpec, random_grid
from companion.planner import plan_path
from companion.track import stops, timed_track
from companion.world import WorldView

SEC_PER_CELL = 1.25  # 1 m cells at 0.8 m/s
MARGIN_S = 3.0
T0 = 1000.0
FISH = 64
REPEATS = 3  # timings of each route and fleet size (`plan_times`)


def ring(fish: int, size: int = 64) -> list[tuple[int, int]]:
    """Fish i's start on a ring of radius ``size / 2 - 3`` round the middle (the ring64 scenario's layout)."""
    c, r = size / 2 - 0.5, size / 2 - 3
    return [(math.floor(c - r * math.cos(2 * math.pi * i / fish)), math.floor(c + r * math.sin(2 * math.pi * i / fish)))
            for i in range(fish)]


def straight_plan(fish: int, a, b) -> Plan:
    first = last = {a: T0, b: T0 + math.dist(a, b) * SEC_PER_CELL}
    cells, times = timed_track(stops([a, b], first, last))
    return Plan("bench", fish, 1, T0, "planned", a, b, tuple(cells), tuple(times))


RING_CONFIG = ROOT / "config" / "ring64.toml"  # its patience is the third run's


@dataclass(frozen=True)
class Variant:
    """One way of planning every fish's route: how many other plans it respects, and the planner's patience."""

    others: int
    patience: int = 0

    @property
    def label(self) -> str:
        return f"{self.others}" + (f", patience {self.patience}" if self.patience else "")


def plan_times(fish: int, seed: int, variants: list[Variant], repeats: int = REPEATS) -> dict[Variant, list[tuple[float, float]]]:
    """For each variant, each fish's (seconds per route, arrival at its goal in fleet s after the start): the
    variants timed back to back, `REPEATS` times in turn (a burst of load on a shared machine then slows all
    alike, not only the part of the run it falls in), the median time of each. The same seed per fish in
    every variant, so that patience cuts the very run it is compared with."""
    spec = GridSpec(rows=64, cols=64, cell_m=1.0, origin_lat=33.8103, origin_lon=-118.3939)
    starts = ring(fish)
    grid = random_grid(64, 64, 0.10, np.random.default_rng(seed))
    for r, c in starts:
        grid[max(r - 1, 0):r + 2, max(c - 1, 0):c + 2] = False
    world = WorldView(spec, grid)
    goals = [starts[(i + fish // 2) % fish] for i in range(fish)]
    plans = [straight_plan(i + 1, starts[i], goals[i]) for i in range(fish)]
    out: dict[Variant, list[tuple[float, float]]] = {v: [] for v in variants}
    for i in range(fish):
        me = i + 1
        took: dict[Variant, list[float]] = {v: [] for v in variants}
        arrival: dict[Variant, float] = {}
        for k in range(repeats):
            for v in variants if k % 2 == 0 else variants[::-1]:
                fleet = FleetState({f: (0 if f != me else 1) for f in range(1, fish + 1)}, 30.0)  # all outrank me
                for j in range(1, v.others + 1):
                    fleet.update_plan(plans[(i + j) % fish])
                kwargs = PlannerConfig(patience=v.patience).kwargs() | {"seed": seed}
                t = time.perf_counter()
                respected = fleet.plans_to_respect(me, 0.0, commit_until=commit_until(T0, SEC_PER_CELL))
                routing = plan_route(world, starts[i], goals[i], T0, respected, kwargs, SEC_PER_CELL, MARGIN_S)
                took[v].append(time.perf_counter() - t)
                assert routing.result is not None
                arrival[v] = routing.result.times[-1] - T0
        for v in variants:
            out[v].append((statistics.median(took[v]), arrival[v]))
    return out


def compare(fish: int, seed: int) -> dict[Variant, list[tuple[float, float]]]:
    """`plan_times` of 3 other plans, all the others, and all the others with the ring config's patience."""
    patience = load_fleet(RING_CONFIG).planner.patience
    plan_path(np.zeros((3, 3), bool), (0, 0), (2, 2), ants=2, iterations=2, seed=0)  # compile the kernels first
    return plan_times(fish, seed, [Variant(3), Variant(fish - 1), Variant(fish - 1, patience)])


def crowd_rows(runs: dict[Variant, list[tuple[float, float]]]) -> list[list]:
    """Per variant: its label, time median, p95 and max (ms), the arrival's mean and largest ratio to that of
    the run without patience with as many plans reserved, and the number of routes."""
    rows = []
    for v, got in runs.items():
        ts = [t for t, _ in got]
        full = runs[Variant(v.others)]
        later = [a / b for (_, a), (_, b) in zip(got, full)]
        rows.append([v.label, f"{statistics.median(ts) * 1e3:.1f}", f"{nearest_rank(ts, 95) * 1e3:.1f}",
                     f"{max(ts) * 1e3:.1f}", f"{statistics.mean(later):.4f}", f"{max(later):.3f}", len(ts)])
    return rows


def p95_ratio(runs: dict[Variant, list[tuple[float, float]]], fish: int) -> float:
    return nearest_rank([t for t, _ in runs[Variant(fish - 1)]], 95) / nearest_rank([t for t, _ in runs[Variant(3)]], 95)


def run_crowd(opts: BenchOptions, progress: Progress) -> BenchOutput:
    """`shoal bench`'s ``crowd``: 64 fish, with the suite's seed."""
    progress.step("64 routes, each with 3 other plans, with 63, and with 63 and patience", n=0)
    runs = compare(FISH, opts.seed)
    progress.step(n=1)
    table = Table("crowd", f"Planning one route on 64 x 64 in a ring of {FISH} crossing fish (ms)",
                  ["other plans reserved", "median", "p95", "max", "arrival / without patience, mean",
                   "max", "routes"])
    table.rows = crowd_rows(runs)
    ratio = p95_ratio(runs, FISH)
    table.notes.append(f"python -m companion.bench.crowd --seed {opts.seed}; each fish plans as the lowest in "
                       "priority, from the fleet state to a route (fallbacks included); arrival: when the route "
                       "reaches the goal, against the same seed's run without patience.")
    target = Target(f"planning under load: p95, 64 x 64, {FISH - 1} other plans against 3", "<= 2 x",
                    f"{ratio:.2f} x ({table.rows[1][2]} ms against {table.rows[0][2]} ms)", ratio <= 2.0)
    return BenchOutput([table], [target])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m companion.bench.crowd", description=__doc__.splitlines()[0])
    ap.add_argument("--fish", type=int, default=FISH)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    if args.fish < 8:
        ap.error("--fish must be at least 8")
    runs = compare(args.fish, args.seed)
    for label, median, p95, most, later, latest, n in crowd_rows(runs):
        print(f"{label:>14} other plans: median {median:>6} ms, p95 {p95:>6} ms, max {most:>6} ms over {n} routes; "
              f"arrival {later} x that without patience in the mean, {latest} x at most")
    print(f"p95 ratio: {p95_ratio(runs, args.fish):.2f} x (target: within 2 x)")
    return 0


BENCHMARK = Benchmark("crowd", "planning one route with 63 other fish's plans reserved, against 3", lambda opts: 1,
                      run_crowd)


if __name__ == "__main__":
    sys.exit(main())
