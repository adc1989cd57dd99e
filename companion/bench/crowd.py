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
over the fish of each route's median.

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

import numpy as np

from companion.agent.planning import plan_route
from companion.bench.core import Benchmark, BenchOptions, BenchOutput, Progress, Table, Target, nearest_rank
from companion.bus import Plan
from companion.config import PlannerConfig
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


def plan_times(fish: int, seed: int, repeats: int = REPEATS) -> tuple[list[float], list[float]]:
    """Seconds per route with 3 other plans reserved and with all the others: for each fish, the two
    timed back to back, `REPEATS` times in alternating order, the median of each (a burst of load on a
    shared machine then slows both alike, not only the half of the run it falls in)."""
    spec = GridSpec(rows=64, cols=64, cell_m=1.0, origin_lat=33.8103, origin_lon=-118.3939)
    starts = ring(fish)
    grid = random_grid(64, 64, 0.10, np.random.default_rng(seed))
    for r, c in starts:
        grid[max(r - 1, 0):r + 2, max(c - 1, 0):c + 2] = False
    world = WorldView(spec, grid)
    goals = [starts[(i + fish // 2) % fish] for i in range(fish)]
    plans = [straight_plan(i + 1, starts[i], goals[i]) for i in range(fish)]
    kwargs = PlannerConfig().kwargs() | {"seed": seed}
    out: dict[int, list[float]] = {3: [], fish - 1: []}
    for i in range(fish):
        me = i + 1
        took: dict[int, list[float]] = {n: [] for n in out}
        for k in range(repeats):
            for others in (3, fish - 1) if k % 2 == 0 else (fish - 1, 3):
                fleet = FleetState({f: (0 if f != me else 1) for f in range(1, fish + 1)}, 30.0)  # all outrank me
                for j in range(1, others + 1):
                    fleet.update_plan(plans[(i + j) % fish])
                t = time.perf_counter()
                respected = fleet.plans_to_respect(me, 0.0, commit_until=commit_until(T0, SEC_PER_CELL))
                routing = plan_route(world, starts[i], goals[i], T0, respected, kwargs, SEC_PER_CELL, MARGIN_S)
                took[others].append(time.perf_counter() - t)
                assert routing.result is not None
        for n, ts in took.items():
            out[n].append(statistics.median(ts))
    return out[3], out[fish - 1]


def compare(fish: int, seed: int) -> tuple[list[float], list[float]]:
    """Seconds per route with 3 other plans reserved and with all the others."""
    plan_path(np.zeros((3, 3), bool), (0, 0), (2, 2), ants=2, iterations=2, seed=0)  # compile the kernels first
    return plan_times(fish, seed)


def run_crowd(opts: BenchOptions, progress: Progress) -> BenchOutput:
    """`shoal bench`'s ``crowd``: 64 fish, with the suite's seed."""
    progress.step("64 routes, each with 3 other plans and with 63", n=0)
    few, many = compare(FISH, opts.seed)
    progress.step(n=1)
    table = Table("crowd", f"Planning one route on 64 x 64 in a ring of {FISH} crossing fish (ms)",
                  ["other plans reserved", "median", "p95", "max", "routes"])
    for n, ts in ((3, few), (FISH - 1, many)):
        table.rows.append([n, f"{statistics.median(ts) * 1e3:.1f}", f"{nearest_rank(ts, 95) * 1e3:.1f}",
                           f"{max(ts) * 1e3:.1f}", len(ts)])
    ratio = nearest_rank(many, 95) / nearest_rank(few, 95)
    table.notes.append(f"python -m companion.bench.crowd --seed {opts.seed}; each fish plans as the lowest in "
                       "priority, from the fleet state to a route (fallbacks included).")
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
    few, many = compare(args.fish, args.seed)
    for name, ts in ((f"{3} other plans", few), (f"{args.fish - 1} other plans", many)):
        print(f"{name:>16}: median {statistics.median(ts) * 1e3:6.1f} ms, p95 {nearest_rank(ts, 95) * 1e3:6.1f} ms, "
              f"max {max(ts) * 1e3:6.1f} ms over {len(ts)} routes")
    ratio = nearest_rank(many, 95) / nearest_rank(few, 95)
    print(f"p95 ratio: {ratio:.2f} x (target: within 2 x)")
    return 0


BENCHMARK = Benchmark("crowd", "planning one route with 63 other fish's plans reserved, against 3", lambda opts: 1,
                      run_crowd)


if __name__ == "__main__":
    sys.exit(main())
