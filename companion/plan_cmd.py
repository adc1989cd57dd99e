"""``shoal plan``: plan one path on a map file and print it (JSON or a short summary), or write it as mission files.

With ``--config FLEET`` the grid (size, cell, origin, depth) comes from a fleet
config, so the map may also be a GeoJSON or QGroundControl ``.plan`` chart
(`companion.charts`; the config's ``[grid] chart`` when ``--map`` is not
given); ``--fish ID`` takes that fish's goal; ``--qgc OUT.plan`` and
``--waypoints OUT.waypoints`` write the route as the mission the companion
would upload (`companion.missionfile`; the start cell stands in for home).

Exit codes: 0 a path was found, 1 no path, 2 bad input. Bad
input is reported as one line on stderr that names the file, field or value
(a malformed map, a start or goal that is blocked or off the grid, a cell that
is not ``R,C``); never a traceback.

Examples
--------
>>> parse_cell("3,4", "--start")
(3, 4)
>>> parse_cell("3;4", "--start")
Traceback (most recent call last):
...
companion.plan_cmd.PlanInputError: --start '3;4': expected R,C (two integers, e.g. 3,4)
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from companion.charts import is_area_file, load_chart
from companion.config import FleetConfig, PlannerConfig, load_fleet
from companion.grid import Cell, MapFormatError, load_map
from companion.mavlink.mission import waypoint_items
from companion.missionfile import write_mission_files
from companion.planner import PlanResult, plan_path

EXIT_OK = 0
EXIT_NO_PATH = 1
EXIT_BAD_INPUT = 2

PROG = "shoal plan"


class PlanInputError(ValueError):
    """A command-line value that cannot be used; the message names the option and the value."""


def parse_cell(text: str, option: str) -> Cell:
    """``"R,C"`` -> ``(R, C)``; anything else is a `PlanInputError` naming ``option``."""
    parts = text.split(",")
    try:
        if len(parts) != 2:
            raise ValueError
        return int(parts[0]), int(parts[1])
    except ValueError:
        raise PlanInputError(f"{option} {text!r}: expected R,C (two integers, e.g. 3,4)") from None


def build_parser() -> argparse.ArgumentParser:
    d = PlannerConfig()
    p = argparse.ArgumentParser(prog=PROG, description="Plan one path on a map file with the adaptive ACO (or A*).")
    p.add_argument("--map", help="MovingAI .map or .npy boolean array (True = blocked); with --config also "
                                 ".geojson or QGroundControl .plan (default: the config's [grid] chart)")
    p.add_argument("--config", metavar="FLEET", help="fleet config: the grid, and the fish of --fish")
    p.add_argument("--fish", type=int, metavar="ID", help="plan for this fish of --config (its goal)")
    p.add_argument("--start", required=True, help="start cell R,C (0-based, row 0 = north)")
    p.add_argument("--goal", help="goal cell R,C (default: the goal of --fish)")
    p.add_argument("--qgc", metavar="OUT.plan", help="write the route as a QGroundControl plan file (needs --config)")
    p.add_argument("--waypoints", metavar="OUT.waypoints",
                   help="write the route as a QGC WPL 110 file, for MAVProxy's wp load (needs --config)")
    p.add_argument("--algorithm", choices=("aco", "astar"), default=d.algorithm)
    p.add_argument("--ants", type=int, default=d.ants, help="colony size m (default %(default)s)")
    p.add_argument("--iterations", type=int, default=d.iterations, help="cycles Nmax (default %(default)s)")
    p.add_argument("--patience", type=int, default=d.patience,
                   help="stop once the best has stood this many cycles (default %(default)s: run all)")
    p.add_argument("--alpha", type=float, default=d.alpha, help="pheromone weight (default %(default)s)")
    p.add_argument("--beta", type=float, default=d.beta, help="heuristic weight (default %(default)s)")
    p.add_argument("--rho", type=float, default=d.rho, help="initial evaporation rate rho_0 (default %(default)s)")
    p.add_argument("--rho-min", type=float, default=d.rho_min, help="minimum evaporation rate (default %(default)s)")
    p.add_argument("--heuristic", choices=("progress", "goal", "euclid", "paper"), default=d.heuristic)
    p.add_argument("--connectivity", type=int, choices=(4, 8), default=d.connectivity)
    p.add_argument("--basic", action="store_true", help="basic ACO (constant rho, no elitist deposit)")
    p.add_argument("--compare", action="store_true",
                   help="also run the other ACO variant (basic vs adaptive) with the same seed")
    p.add_argument("--seed", type=int, default=None, help="random seed (default: drawn and reported)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of a summary")
    p.add_argument("--plot", metavar="OUT.png", help="draw the map, paths and convergence curve(s)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        cfg, grid, start, goal = _read_inputs(args)
        result, other = _plan(args, grid, start, goal)
    except (PlanInputError, MapFormatError) as exc:
        print(f"{PROG}: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except ValueError as exc:  # plan_path's parameter checks (start and goal were checked above)
        print(f"{PROG}: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if args.json:
        out = result.to_json()
        if other is not None:
            out["compare"] = other.to_json()
        print(json.dumps(out))
    else:
        print(summary(args.map, grid, result, other))
    if result.ok and (args.qgc or args.waypoints):
        try:
            items = waypoint_items([cfg.grid.cell_latlon(c) for c in result.waypoints], cfg.grid.cell_latlon(start),
                                   cfg.grid.depth_m)
            write_mission_files(items, args.qgc, args.waypoints)
        except OSError as exc:
            print(f"{PROG}: cannot write {exc.filename}: {exc.strerror or exc}", file=sys.stderr)
            return EXIT_BAD_INPUT
    if args.plot:
        from companion import plot  # matplotlib only when a figure is asked for

        try:
            plot.plot_plan(grid, result, args.plot, compare=other, title=args.map)
        except OSError as exc:
            print(f"{PROG}: --plot {args.plot}: cannot write ({exc.strerror or exc})", file=sys.stderr)
            return EXIT_BAD_INPUT
    return EXIT_OK if result.ok else EXIT_NO_PATH


def _read_inputs(args) -> tuple[FleetConfig | None, np.ndarray, Cell, Cell]:
    cfg = load_fleet(args.config) if args.config else None
    start = parse_cell(args.start, "--start")
    goal = parse_cell(args.goal, "--goal") if args.goal else _fish_goal(args, cfg)
    args.map = args.map or (str(cfg.chart) if cfg is not None and cfg.chart is not None else None)
    if args.map is None:
        raise PlanInputError("--map is required (or a --config whose [grid] has a chart)")
    if cfg is None and (args.qgc or args.waypoints or is_area_file(args.map)):
        raise PlanInputError("--qgc, --waypoints and GeoJSON or .plan maps need --config (the grid's position)")
    grid = load_chart(args.map, cfg.grid) if cfg is not None else load_map(args.map)
    rows, cols = grid.shape
    for option, (r, c) in (("--start", start), ("--goal", goal)):
        if not (0 <= r < rows and 0 <= c < cols):
            raise PlanInputError(f"{option} {r},{c} is off the {rows} x {cols} grid of {args.map}")
        if grid[r, c]:
            raise PlanInputError(f"{option} {r},{c} is a blocked cell of {args.map}")
    if args.compare and args.algorithm != "aco":
        raise PlanInputError("--compare compares adaptive with basic ACO; it needs --algorithm aco")
    return cfg, grid, start, goal


def _fish_goal(args, cfg: FleetConfig | None) -> Cell:
    if args.fish is None:
        raise PlanInputError("--goal is required (or --fish ID with --config)")
    if cfg is None:
        raise PlanInputError("--fish needs --config")
    fish = next((f for f in cfg.fish if f.id == args.fish), None)
    if fish is None:
        raise PlanInputError(f"--fish {args.fish}: no such fish in {cfg.source}")
    return fish.goal


def _plan(args, grid, start, goal) -> tuple[PlanResult, PlanResult | None]:
    """The asked-for run and, with ``--compare``, the other ACO variant on the same seed."""
    seed = args.seed if args.seed is not None else int(np.random.default_rng().integers(2**31 - 1))
    kw = dict(ants=args.ants, iterations=args.iterations, patience=args.patience, alpha=args.alpha, beta=args.beta,
              rho=args.rho, rho_min=args.rho_min, connectivity=args.connectivity,
              heuristic=args.heuristic, seed=seed, algorithm=args.algorithm)
    result = plan_path(grid, start, goal, adaptive=not args.basic, **kw)
    other = plan_path(grid, start, goal, adaptive=args.basic, **kw) if args.compare else None
    return result, other


def _describe(r: PlanResult) -> str:
    p = r.params
    if p["algorithm"] == "astar":
        name = "A*"
    else:
        name = "adaptive ACO" if p["adaptive"] else "basic ACO"
    if not r.ok:
        return f"{name}: no path ({r.elapsed_s * 1e3:.1f} ms)"
    text = (f"{name}: length {r.length:.3f} over {len(r.cells)} cells, "
            f"smoothed {r.smoothed_length:.3f} with {len(r.waypoints)} waypoints, {r.elapsed_s * 1e3:.1f} ms")
    if p["algorithm"] == "aco":
        ran = "" if len(r.history) == p["iterations"] else f" (stopped after {len(r.history)}: patience {p['patience']})"
        text += f", best at cycle {r.best_iteration + 1} of {p['iterations']}{ran}, seed {p['seed']}"
    return text


def summary(map_path: str, grid: np.ndarray, result: PlanResult, other: PlanResult | None = None) -> str:
    """The human-readable output of ``shoal plan`` (without ``--json``)."""
    p = result.params
    lines = [f"{map_path}: {grid.shape[0]} x {grid.shape[1]}, start {tuple(p['start'])} -> goal {tuple(p['goal'])}",
             _describe(result)]
    if other is not None:
        lines.append(_describe(other))
    if result.ok:
        lines.append("waypoints: " + " ".join(f"{r},{c}" for r, c in result.waypoints))
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
