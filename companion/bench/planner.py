"""The ``planner`` benchmark: adaptive and basic ACO against the exact optimum (A*) and the paper's Table 1.

What is measured:

* maps: seeded random ``n x n`` grids (`companion.grid.random_grid`), start at
  the north-west corner and goal at the south-east corner, each with the
  cells around it cleared (a 2 x 2 corner square: the cell and its ring inside
  the grid). Maps are drawn until ``trials`` of them have a path by the exact
  search (at most 4 x trials draws); only those count. Success rate = maps on
  which the ACO found a path / maps on which A* found one.
* per setting (size, density) and variant (adaptive ACO, basic ACO, A*): success
  rate, mean ratio of grid length to the optimal 8-connected length, median and
  p95 planning time (``PlanResult.elapsed_s``, warm: one untimed plan first so
  numba's compile or cache load is not timed), cycles to best (median of
  ``best_iteration + 1``).
* the paper's Table 1 setting (30 x 30, 20 %, 50 ants, alpha 1, beta 5, 100
  cycles, rho_min 0.1) beside the paper's own figures, with A* as the yardstick;
  also on ``config/maps/paper30.map`` (over seeds) when that file exists.
* the heuristics (``progress``, ``goal``, ``euclid``, ``paper``) on 30 x 30 20 % and
  100 x 100 25 %, so the README can justify the default.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from companion.bench.core import ROOT, TARGETS, Benchmark, BenchOptions, BenchOutput, Progress, Table, Target
from companion.config import PlannerConfig
from companion.grid import MapFormatError, load_map, random_grid
from companion.planner import plan_path

PAPER_MAP = ROOT / "config" / "maps" / "paper30.map"

PAPER_TABLE1 = {  # Cai & Deng, Table 1: path length and MATLAB time in two maps
    "adaptive": ("43.35 / 43.01", "65 s / 64 s"),
    "basic": ("48.18 / 44.77", "95 s / 85 s"),
}
VARIANTS = {"adaptive": dict(adaptive=True), "basic": dict(adaptive=False), "A*": dict(algorithm="astar")}
HEURISTICS = ("progress", "goal", "euclid", "paper")
# With the default heuristic nearly every ant walks a shortest path, so adaptive and basic
# ACO tie; Table 1 also compares them with the heuristics of classic grid ACO, where they differ.
TABLE1_HEURISTICS = ("euclid", "paper")


@dataclass(frozen=True)
class Setting:
    size: int
    density: float

    @property
    def label(self) -> str:
        return f"{self.size} x {self.size} {self.density:.0%}"


@dataclass(frozen=True)
class Case:
    """A map with a path between its corners; ``optimal`` is the exact 8-connected length."""

    grid: np.ndarray
    start: tuple[int, int]
    goal: tuple[int, int]
    optimal: float
    index: int


@dataclass(frozen=True)
class Run:
    found: bool
    length: float
    ratio: float
    ms: float
    cycles_to_best: int


@dataclass(frozen=True)
class Stats:
    maps: int
    success: float
    mean_ratio: float
    mean_length: float
    median_ms: float
    p95_ms: float
    median_cycles: float

    @classmethod
    def of(cls, runs: Sequence[Run]) -> Stats:
        found = [r for r in runs if r.found]
        ms = np.array([r.ms for r in runs])
        return cls(
            maps=len(runs),
            success=len(found) / len(runs) if runs else math.nan,
            mean_ratio=float(np.mean([r.ratio for r in found])) if found else math.nan,
            mean_length=float(np.mean([r.length for r in found])) if found else math.nan,
            median_ms=float(np.median(ms)) if runs else math.nan,
            p95_ms=float(np.percentile(ms, 95)) if runs else math.nan,
            median_cycles=float(np.median([r.cycles_to_best for r in found])) if found else math.nan,
        )


def corner_case(setting: Setting, seed: int, draw: int) -> tuple[np.ndarray, tuple[int, int], tuple[int, int]]:
    """Seeded random map with start and goal at opposite corners and the 2 x 2 square at each cleared.

    >>> g, s, t = corner_case(Setting(6, 0.9), seed=0, draw=0)
    >>> s, t, bool(g[:2, :2].any() or g[-2:, -2:].any())
    ((0, 0), (5, 5), False)
    """
    n = setting.size
    grid = random_grid(n, n, setting.density, np.random.default_rng([seed, n, round(setting.density * 1000), draw]))
    grid[:2, :2] = False
    grid[-2:, -2:] = False
    return grid, (0, 0), (n - 1, n - 1)


def solvable_cases(setting: Setting, trials: int, seed: int) -> tuple[list[Case], int]:
    """``trials`` maps with a path (fewer if 4 x trials draws do not give them), and the number drawn."""
    cases: list[Case] = []
    draws = 0
    while len(cases) < trials and draws < 4 * trials:
        grid, start, goal = corner_case(setting, seed, draws)
        r = plan_path(grid, start, goal, algorithm="astar")
        if r.ok:
            cases.append(Case(grid, start, goal, r.length, draws))
        draws += 1
    return cases, draws


def measure(cases: Sequence[Case], kwargs: dict, seed: int, progress: Progress, label: str) -> list[Run]:
    """Plan every case with ``kwargs`` (seed per case), after one untimed warm-up plan."""
    cfg = PlannerConfig().kwargs() | kwargs
    if cases:
        c = cases[0]
        plan_path(c.grid, c.start, c.goal, **(cfg | {"seed": seed, "iterations": 2}))
    runs = []
    for c in cases:
        r = plan_path(c.grid, c.start, c.goal, **(cfg | {"seed": seed * 1_000_003 + c.index}))
        runs.append(Run(r.ok, r.length, r.length / c.optimal if c.optimal > 0 else 1.0,
                        r.elapsed_s * 1e3, r.best_iteration + 1))
        progress.step(label)
    return runs


def _fmt(v: float, digits: int = 1) -> str:
    return "—" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{digits}f}"


def _pct(v: float) -> str:
    return "—" if math.isnan(v) else f"{100 * v:.1f} %"


def paired_mean_lengths(a: Sequence[Run], b: Sequence[Run]) -> tuple[float, float, int]:
    """Mean length of two variants over the maps on which both found a path."""
    both = [(x.length, y.length) for x, y in zip(a, b) if x.found and y.found]
    if not both:
        return math.nan, math.nan, 0
    la, lb = zip(*both)
    return float(np.mean(la)), float(np.mean(lb)), len(both)


# --------------------------------------------------------------------------
# Planner suite: the plan of work and the tables
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class PlannerPlan:
    scaling: list[tuple[Setting, int]]  # (setting, trials)
    heuristics: list[tuple[Setting, int, tuple[str, ...]]]
    table1_trials: int  # adaptive vs basic with the classic heuristics, on the paper's setting
    paper_map_seeds: int


def planner_plan(opts: BenchOptions) -> PlannerPlan:
    n = opts.trials
    sizes = (30, 60, 100) if opts.quick else (30, 60, 100, 200)
    scaling = []
    for size in sizes:
        for density in (0.2, 0.3) if size != 100 else (0.2, 0.25, 0.3):
            scaling.append((Setting(size, density), n if size <= 100 else max(n // 4, 3)))
    h_trials = max(n // 5, 3)
    heuristics = [(Setting(30, 0.2), h_trials, HEURISTICS), (Setting(100, 0.25), h_trials, HEURISTICS)]
    return PlannerPlan(scaling, heuristics, max(n // 2, 3), n if PAPER_MAP.is_file() else 0)


def planner_work(opts: BenchOptions) -> int:
    p = planner_plan(opts)
    return (sum(t * len(VARIANTS) for _, t in p.scaling)
            + sum(t * (len(h) - 1) for _, t, h in p.heuristics)  # "progress" reuses the scaling runs
            + 2 * len(TABLE1_HEURISTICS) * p.table1_trials
            + 2 * p.paper_map_seeds)


def run_planner(opts: BenchOptions, progress: Progress) -> BenchOutput:
    plan = planner_plan(opts)
    cases: dict[Setting, list[Case]] = {}
    drawn: dict[Setting, int] = {}
    runs: dict[tuple[Setting, str], list[Run]] = {}
    for setting, trials in plan.scaling:
        progress.step(f"maps {setting.label}", 0)
        cases[setting], drawn[setting] = solvable_cases(setting, trials, opts.seed)
        for name, kw in VARIANTS.items():
            runs[setting, name] = measure(cases[setting], kw, opts.seed, progress, f"{setting.label} {name}")
    h_runs: dict[tuple[Setting, str], list[Run]] = {}
    for setting, trials, heuristics in plan.heuristics:
        for h in heuristics:
            if h == "progress":
                h_runs[setting, h] = runs[setting, "adaptive"][:trials]
            else:
                h_runs[setting, h] = measure(cases[setting][:trials], {"heuristic": h}, opts.seed, progress,
                                             f"{setting.label} heuristic {h}")
    paper = Setting(30, 0.2)
    classic: dict[tuple[str, str], list[Run]] = {}
    for h in TABLE1_HEURISTICS:
        for name in ("adaptive", "basic"):
            classic[h, name] = measure(cases[paper][: plan.table1_trials], VARIANTS[name] | {"heuristic": h},
                                       opts.seed, progress, f"{paper.label} {name} {h}")
    paper_map = run_paper_map(plan.paper_map_seeds, opts.seed, progress)
    out = BenchOutput()
    out.tables.append(table1(runs, paper, paper_map, classic))
    out.tables.append(scaling_table(plan, runs, drawn))
    out.tables.append(heuristic_table(plan, h_runs))
    out.targets.extend(planner_targets(runs, paper, Setting(100, 0.25), classic))
    return out


def run_paper_map(n_seeds: int, seed: int, progress: Progress) -> dict[str, list[Run]] | None:
    """Adaptive and basic ACO on ``config/maps/paper30.map`` (fish 1: (0, 0) -> (29, 29)) over seeds."""
    if n_seeds == 0:
        return None
    try:
        grid = load_map(PAPER_MAP)
    except MapFormatError:
        return None
    start, goal = (0, 0), (grid.shape[0] - 1, grid.shape[1] - 1)
    exact = plan_path(grid, start, goal, algorithm="astar")
    if not exact.ok:
        return None
    cases = [Case(grid, start, goal, exact.length, i) for i in range(n_seeds)]
    out = {name: measure(cases, VARIANTS[name], seed, progress, f"paper30.map {name}") for name in ("adaptive", "basic")}
    out["A*"] = [Run(True, exact.length, 1.0, exact.elapsed_s * 1e3, 1)]
    return out


def table1(runs, paper: Setting, paper_map, classic) -> Table:
    t = Table("table1_paper", "Table 1 (the paper's setting: 30 x 30, 20 % obstacles, 50 ants, 100 cycles)",
              ["algorithm", "paper: length map 1 / map 2", "paper: time (MATLAB)",
               "shoal: mean length, paper30.map", "shoal: mean length, random maps", "shoal: mean length / optimal",
               "shoal: median time", "shoal: p95 time"])
    for name in VARIANTS:
        s = Stats.of(runs[paper, name])
        pm = Stats.of(paper_map[name]).mean_length if paper_map else math.nan
        p_len, p_time = PAPER_TABLE1.get(name, ("—", "—"))
        t.rows.append([f"{name} ACO" if name != "A*" else "A* (exact)", p_len, p_time, _fmt(pm, 2),
                       _fmt(s.mean_length, 2), _fmt(s.mean_ratio, 4), f"{_fmt(s.median_ms)} ms", f"{_fmt(s.p95_ms)} ms"])
    for (h, name), rs in classic.items():
        s = Stats.of(rs)
        p_len, p_time = PAPER_TABLE1[name]
        t.rows.append([f"{name} ACO, eta {h}", p_len, p_time, "", f"{_fmt(s.mean_length, 2)} ({s.maps} maps)",
                       _fmt(s.mean_ratio, 4), f"{_fmt(s.median_ms)} ms", f"{_fmt(s.p95_ms)} ms"])
    t.notes += [
        f"random maps: {len(runs[paper, 'adaptive'])} seeded 30 x 30 maps at 20 %, corner (0, 0) to corner (29, 29); "
        "the paper's two maps are not published, so compare lengths through the ratio to the optimum (A*), "
        "not with the paper's absolute numbers.",
        "paper30.map: shoal's 30 x 30 map (config/maps/paper30.map), fish 1's route (0, 0) -> (29, 29), "
        "one run per seed" if paper_map else "paper30.map: not present, column left empty",
        "times: shoal's numba kernels, warm, planning only (elapsed_s); the paper's are MATLAB seconds.",
    ]
    return t


def scaling_table(plan: PlannerPlan, runs, drawn) -> Table:
    t = Table("scaling", "Scaling: map size and obstacle density",
              ["map", "maps (solvable / drawn)", "algorithm", "success", "mean length / optimal",
               "median time", "p95 time", "cycles to best (median)"])
    for setting, _ in plan.scaling:
        for name in VARIANTS:
            s = Stats.of(runs[setting, name])
            t.rows.append([setting.label, f"{s.maps} / {drawn[setting]}", name, _pct(s.success),
                           _fmt(s.mean_ratio, 4), f"{_fmt(s.median_ms)} ms", f"{_fmt(s.p95_ms)} ms",
                           _fmt(s.median_cycles, 0) if name != "A*" else "—"])
    t.notes.append("success = maps on which the planner found a path / maps on which A* found one; "
                   "cycles to best = best_iteration + 1 (1 = found in the first cycle).")
    return t


def heuristic_table(plan: PlannerPlan, h_runs) -> Table:
    t = Table("heuristics", "Heuristic eta (adaptive ACO, paper parameters otherwise)",
              ["map", "heuristic", "maps", "success", "mean length / optimal", "median time", "p95 time",
               "cycles to best (median)"])
    for setting, _, heuristics in plan.heuristics:
        for h in heuristics:
            s = Stats.of(h_runs[setting, h])
            t.rows.append([setting.label, h + (" (default)" if h == PlannerConfig().heuristic else ""), s.maps,
                           _pct(s.success), _fmt(s.mean_ratio, 4), f"{_fmt(s.median_ms)} ms",
                           f"{_fmt(s.p95_ms)} ms", _fmt(s.median_cycles, 0)])
    t.notes.append("progress: 1 / (1 + l_ij + d(j) - d(i)) with d the obstacle-aware distance to the goal; "
                   "goal: 1 / (d(j) + 1) (what grid-ACO planners commonly use); euclid: 1 / (straight-line distance + 1); "
                   "paper: the literal 1 / d_ij of adjacent cells. The same first maps of each setting.")
    return t


def planner_targets(runs, paper: Setting, big: Setting, classic) -> list[Target]:
    sp, sb = Stats.of(runs[paper, "adaptive"]), Stats.of(runs[big, "adaptive"])
    out = [
        Target(TARGETS[0][0], TARGETS[0][1], f"{sp.median_ms:.1f} ms", sp.median_ms <= 15.0),
        Target(TARGETS[1][0], TARGETS[1][1], f"{sp.mean_ratio:.4f}", sp.mean_ratio <= 1.005),
        Target(TARGETS[2][0], TARGETS[2][1], _pct(sp.success), sp.success >= 1.0),
        Target(TARGETS[3][0], TARGETS[3][1], f"{sb.median_ms:.1f} ms", sb.median_ms <= 150.0),
        Target(TARGETS[4][0], TARGETS[4][1], _pct(sb.success), sb.success >= 0.99),
        Target(TARGETS[5][0], TARGETS[5][1], f"{sb.mean_ratio:.4f}", sb.mean_ratio <= 1.02),
    ]
    pairs = [(setting.label, runs[setting, "adaptive"], runs[setting, "basic"]) for setting in (paper, big)]
    pairs += [(f"{paper.label} eta {h}", classic[h, "adaptive"], classic[h, "basic"]) for h in TABLE1_HEURISTICS]
    parts, ok = [], True
    for label, ra, rb in pairs:
        a, b, n = paired_mean_lengths(ra, rb)
        parts.append(f"{label}: {a:.3f} vs {b:.3f} ({n} maps)")
        ok = ok and n > 0 and a <= b + 1e-9
    out.append(Target(TARGETS[6][0], TARGETS[6][1], "; ".join(parts), ok))
    return out


BENCHMARK = Benchmark("planner", "adaptive vs basic ACO vs A* on seeded random maps; the paper's Table 1",
                      planner_work, run_planner)
