"""``shoal bench``: the planner against the exact optimum and the paper, and the SPEC section 8 targets.

What is measured (planner suite, the only one so far):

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

Adding a benchmark (mission upload latency, obstacle -> new mission latency, the
16-fish fleet): write a function ``run(opts, progress) -> BenchOutput`` and a
``work(opts) -> int`` (how many progress units it will report), and call
``register(Benchmark(name, describe, work, run))`` below the planner suite. Its
tables are written to the Markdown and CSV like the planner's, and its
`Target` results replace the "not measured" rows of the targets table (matched
by ``Target.what``).
"""

from __future__ import annotations

import argparse
import csv
import datetime as _dt
import math
import os
import platform
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from companion.config import PlannerConfig
from companion.grid import MapFormatError, load_map, random_grid
from companion.planner import plan_path

ROOT = Path(__file__).resolve().parent.parent
PAPER_MAP = ROOT / "config" / "maps" / "paper30.map"

# --------------------------------------------------------------------------
# Tables, targets, the registry of benchmarks
# --------------------------------------------------------------------------


@dataclass
class Table:
    """One result table: written as a Markdown section and as ``<name>.csv``."""

    name: str
    title: str
    columns: list[str]
    rows: list[list] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    def markdown(self) -> str:
        """The table as GitHub Markdown.

        >>> print(Table("t", "T", ["a", "b"], [[1, "x"]]).markdown())
        ### T
        <BLANKLINE>
        | a | b |
        | --- | --- |
        | 1 | x |
        """
        lines = [f"### {self.title}", "", "| " + " | ".join(self.columns) + " |",
                 "| " + " | ".join("---" for _ in self.columns) + " |"]
        lines += ["| " + " | ".join(str(v) for v in row) + " |" for row in self.rows]
        if self.notes:
            lines += [""] + [f"- {n}" for n in self.notes]
        return "\n".join(lines)

    def write_csv(self, directory: Path) -> Path:
        path = directory / f"{self.name}.csv"
        with path.open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow(self.columns)
            w.writerows(self.rows)
        return path


@dataclass(frozen=True)
class Target:
    """One row of SPEC section 8: what, the target, the measured figure and whether it was met."""

    what: str
    target: str
    measured: str
    passed: bool | None  # None: not measured


@dataclass
class BenchOutput:
    tables: list[Table] = field(default_factory=list)
    targets: list[Target] = field(default_factory=list)


@dataclass(frozen=True)
class BenchOptions:
    quick: bool = False
    trials: int = 100
    seed: int = 0


@dataclass(frozen=True)
class Benchmark:
    name: str
    describe: str
    work: Callable[[BenchOptions], int]
    run: Callable[[BenchOptions, "Progress"], BenchOutput]


BENCHMARKS: dict[str, Benchmark] = {}


def register(bench: Benchmark) -> Benchmark:
    """Add a benchmark to ``shoal bench`` (run in registration order)."""
    BENCHMARKS[bench.name] = bench
    return bench


# SPEC section 8, in its order; a benchmark's Target with the same ``what`` fills the row.
SPEC_TARGETS = [
    ("paper setting 30 x 30 20 %: median planning time (warm)", "<= 15 ms"),
    ("paper setting: mean grid length / optimal", "<= 1.005"),
    ("paper setting: success", "100 %"),
    ("100 x 100 25 %: median planning time (warm)", "<= 150 ms"),
    ("100 x 100 25 %: success", ">= 99 %"),
    ("100 x 100 25 %: mean grid length / optimal", "<= 1.02"),
    ("adaptive vs basic: mean length", "adaptive <= basic"),
    ("obstacle report -> new mission accepted", "p95 <= 250 ms on loopback"),
    ("20-item mission upload", "<= 100 ms on loopback; completes under 30 % loss"),
    ("fleet: 16 fish on 64 x 64", "zero collisions, all arrive"),
]


class Progress:
    """A text progress bar on stderr, redrawn in place with ``\\r``."""

    WIDTH = 30

    def __init__(self, total: int, stream=None):
        self.total = max(total, 1)
        self.done = 0
        self.stream = stream if stream is not None else sys.stderr
        self.label = ""
        self.t0 = time.monotonic()

    def step(self, label: str | None = None, n: int = 1) -> None:
        self.done = min(self.done + n, self.total)
        if label is not None:
            self.label = label
        self.draw()

    def draw(self) -> None:
        filled = round(self.WIDTH * self.done / self.total)
        bar = "#" * filled + "-" * (self.WIDTH - filled)
        elapsed = time.monotonic() - self.t0
        self.stream.write(f"\r[{bar}] {self.done}/{self.total} {elapsed:5.0f} s  {self.label:<40.40}")
        self.stream.flush()

    def close(self) -> None:
        self.stream.write("\n")
        self.stream.flush()


# --------------------------------------------------------------------------
# Planner suite: maps, runs, statistics
# --------------------------------------------------------------------------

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
                   "goal: 1 / (d(j) + 1) (SPEC's suggestion); euclid: 1 / (straight-line distance + 1); "
                   "paper: the literal 1 / d_ij of adjacent cells. The same first maps of each setting.")
    return t


def planner_targets(runs, paper: Setting, big: Setting, classic) -> list[Target]:
    sp, sb = Stats.of(runs[paper, "adaptive"]), Stats.of(runs[big, "adaptive"])
    out = [
        Target(SPEC_TARGETS[0][0], SPEC_TARGETS[0][1], f"{sp.median_ms:.1f} ms", sp.median_ms <= 15.0),
        Target(SPEC_TARGETS[1][0], SPEC_TARGETS[1][1], f"{sp.mean_ratio:.4f}", sp.mean_ratio <= 1.005),
        Target(SPEC_TARGETS[2][0], SPEC_TARGETS[2][1], _pct(sp.success), sp.success >= 1.0),
        Target(SPEC_TARGETS[3][0], SPEC_TARGETS[3][1], f"{sb.median_ms:.1f} ms", sb.median_ms <= 150.0),
        Target(SPEC_TARGETS[4][0], SPEC_TARGETS[4][1], _pct(sb.success), sb.success >= 0.99),
        Target(SPEC_TARGETS[5][0], SPEC_TARGETS[5][1], f"{sb.mean_ratio:.4f}", sb.mean_ratio <= 1.02),
    ]
    pairs = [(setting.label, runs[setting, "adaptive"], runs[setting, "basic"]) for setting in (paper, big)]
    pairs += [(f"{paper.label} eta {h}", classic[h, "adaptive"], classic[h, "basic"]) for h in TABLE1_HEURISTICS]
    parts, ok = [], True
    for label, ra, rb in pairs:
        a, b, n = paired_mean_lengths(ra, rb)
        parts.append(f"{label}: {a:.3f} vs {b:.3f} ({n} maps)")
        ok = ok and n > 0 and a <= b + 1e-9
    out.append(Target(SPEC_TARGETS[6][0], SPEC_TARGETS[6][1], "; ".join(parts), ok))
    return out


register(Benchmark("planner", "adaptive vs basic ACO vs A* on seeded random maps; the paper's Table 1",
                   planner_work, run_planner))

# --------------------------------------------------------------------------
# Further benchmarks (companion engineer): mission upload latency, obstacle ->
# new-mission latency, the 16-fish fleet. register(Benchmark(...)) here; see
# the module docstring.
# --------------------------------------------------------------------------

import companion.bench_replan  # noqa: E402,F401  registers "replan" and "upload" (it imports register from here)
import companion.bench_fleet  # noqa: E402,F401  registers "fleet"
import companion.bench_moving  # noqa: E402,F401  registers "moving"


# --------------------------------------------------------------------------
# Report
# --------------------------------------------------------------------------


def machine_info() -> dict[str, str]:
    import numba

    return {
        "date": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "cpu count": str(os.cpu_count()),
        "cpu": platform.processor() or platform.machine(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "numba": numba.__version__,
        "load average at start (1/5/15 min)": " / ".join(f"{v:.2f}" for v in _load_average()),
    }


def _load_average() -> tuple[float, float, float]:
    """The 1/5/15-minute load average (other work on a shared machine skews the times)."""
    return os.getloadavg() if hasattr(os, "getloadavg") else (math.nan,) * 3


def targets_table(measured: list[Target]) -> Table:
    by_what = {t.what: t for t in measured}
    t = Table("targets", "Targets (SPEC section 8)", ["what", "target", "measured", "result"])
    rows = [by_what.get(w, Target(w, target, "not measured (no benchmark registered yet)", None))
            for w, target in SPEC_TARGETS]
    rows += [m for m in measured if m.what not in {w for w, _ in SPEC_TARGETS}]
    for r in rows:
        t.rows.append([r.what, r.target, r.measured, {True: "PASS", False: "MISS", None: "—"}[r.passed]])
    return t


def render_markdown(command: str, info: dict[str, str], opts: BenchOptions, tables: list[Table],
                    seconds: float) -> str:
    cfg = PlannerConfig()
    lines = ["## Benchmark", "", f"Command: `{command}` ({seconds:.0f} s)", "",
             "Machine: " + "; ".join(f"{k} {v}" for k, v in info.items()) + ".", "",
             f"Planner parameters: ants {cfg.ants}, cycles {cfg.iterations}, alpha {cfg.alpha}, beta {cfg.beta}, "
             f"rho_0 {cfg.rho}, rho_min {cfg.rho_min}, stall {cfg.stall}, heuristic {cfg.heuristic}, "
             f"{cfg.connectivity}-connected; trials {opts.trials}{' (quick)' if opts.quick else ''}, "
             f"seed {opts.seed}. Times are medians unless marked p95.", ""]
    for t in tables:
        lines += [t.markdown(), ""]
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="shoal bench", description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="fewer trials, no 200 x 200 (under a minute)")
    p.add_argument("--out", default="bench-out", help="directory for bench.md and the CSV files (default %(default)s)")
    p.add_argument("--trials", type=int, default=None, help="maps per setting (default 100, quick 10)")
    p.add_argument("--seed", type=int, default=0, help="seed of the maps and the colonies (default 0)")
    p.add_argument("--only", nargs="*", metavar="NAME",
                   help=f"run only these benchmarks ({', '.join(BENCHMARKS)})")
    return p


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    trials = args.trials if args.trials is not None else (10 if args.quick else 100)
    if trials < 1:
        print(f"shoal bench: --trials must be >= 1, not {trials}", file=sys.stderr)
        return 2
    unknown = [n for n in args.only or [] if n not in BENCHMARKS]
    if unknown:
        print(f"shoal bench: --only {unknown[0]!r}: no such benchmark (have {', '.join(BENCHMARKS)})",
              file=sys.stderr)
        return 2
    opts = BenchOptions(quick=args.quick, trials=trials, seed=args.seed)
    chosen = [BENCHMARKS[n] for n in (args.only or BENCHMARKS)]
    info = machine_info()
    t0 = time.monotonic()
    progress = Progress(sum(b.work(opts) for b in chosen))
    outputs = []
    for b in chosen:
        outputs.append(b.run(opts, progress))
    progress.close()
    tables = [targets_table([t for o in outputs for t in o.targets])] + [t for o in outputs for t in o.tables]
    command = "shoal bench " + " ".join(argv) if argv else "shoal bench"
    info["load average at end"] = " / ".join(f"{v:.2f}" for v in _load_average())
    text = render_markdown(command.strip(), info, opts, tables, time.monotonic() - t0)
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
        (out / "bench.md").write_text(text + "\n")
        for t in tables:
            t.write_csv(out)
    except OSError as exc:
        print(f"shoal bench: --out {out}: cannot write ({exc.strerror or exc})", file=sys.stderr)
        return 2
    print(text)
    return 0


if __name__ == "__main__":
    # run the imported module's main, not this copy's: `companion.bench_replan` registers its
    # benchmarks into `companion.bench`, which `python -m` would otherwise load a second time
    from companion import bench as _bench

    sys.exit(_bench.main())
