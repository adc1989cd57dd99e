"""Figures of a plan: the map with its grid and smoothed paths (the paper's Fig. 2) and the convergence curve.

matplotlib is imported here only, with the Agg canvas (no display, no pyplot
global state), and this module is imported only by ``shoal plan --plot`` and
the benchmark, never by the daemon or the planner.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import ListedColormap
from matplotlib.figure import Figure

from companion.planner import PlanResult

FREE_COLOUR = "#ffffff"
BLOCKED_COLOUR = "#303030"
GRID_PATH_COLOUR = "#1f77b4"
SMOOTH_PATH_COLOUR = "#d62728"
BASIC_COLOUR = "#ff7f0e"
MAX_GRID_LINES = 120  # above this many rows or columns the cell lines would only blacken the map


def plot_plan(grid, result: PlanResult, out_path, compare: PlanResult | None = None, title: str = "") -> Path:
    """Write a PNG: the map with the plan on the left, best length per cycle on the right.

    Parameters
    ----------
    grid : 2-D bool array, True = blocked
    result : PlanResult
        The plan drawn on the map (grid path and smoothed waypoints).
    out_path : path of the PNG to write
    compare : PlanResult, optional
        The other ACO variant on the same seed (``shoal plan --compare``); its
        convergence curve is drawn beside the first, its path faintly on the map.
    title : str
        Shown above the map (e.g. the map file name).

    Returns
    -------
    Path
        ``out_path``.
    """
    grid = np.asarray(grid, bool)
    fig = Figure(figsize=(12, 5.6), layout="constrained")
    FigureCanvasAgg(fig)
    ax_map, ax_conv = fig.subplots(1, 2, width_ratios=[1.1, 1])
    draw_map(ax_map, grid, result, compare)
    ax_map.set_title(f"{title}  {grid.shape[0]} x {grid.shape[1]}".strip())
    draw_convergence(ax_conv, [r for r in (result, compare) if r is not None])
    out_path = Path(out_path)
    fig.savefig(out_path, dpi=110)
    return out_path


def _label(r: PlanResult) -> str:
    if r.params.get("algorithm") == "astar":
        return "A*"
    return "adaptive ACO" if r.params.get("adaptive", True) else "basic ACO"


def draw_map(ax, grid: np.ndarray, result: PlanResult, compare: PlanResult | None = None) -> None:
    """Obstacles, cell lines, start, goal, the grid path and the smoothed path; cell (r, c) is at x = c, y = r."""
    rows, cols = grid.shape
    ax.imshow(grid, cmap=ListedColormap([FREE_COLOUR, BLOCKED_COLOUR]), vmin=0, vmax=1,
              interpolation="nearest", origin="upper", extent=(-0.5, cols - 0.5, rows - 0.5, -0.5))
    if max(rows, cols) <= MAX_GRID_LINES:
        ax.set_xticks(np.arange(-0.5, cols, 1), minor=True)
        ax.set_yticks(np.arange(-0.5, rows, 1), minor=True)
        ax.grid(which="minor", color="#c8c8c8", linewidth=0.4)
        ax.tick_params(which="minor", length=0)
    if compare is not None and compare.ok:
        cr, cc = np.array(compare.cells).T
        ax.plot(cc, cr, "-", color=BASIC_COLOUR, lw=1.2, alpha=0.6,
                label=f"{_label(compare)} grid path ({compare.length:.2f})")
    if result.ok:
        gr, gc = np.array(result.cells).T
        ax.plot(gc, gr, "-", color=GRID_PATH_COLOUR, lw=1.8, label=f"{_label(result)} grid path ({result.length:.2f})")
        wr, wc = np.array(result.waypoints).T
        ax.plot(wc, wr, "--o", color=SMOOTH_PATH_COLOUR, lw=1.6, ms=3.5,
                label=f"smoothed ({result.smoothed_length:.2f}, {len(result.waypoints)} waypoints)")
    else:
        ax.text(0.5, 0.5, "no path", transform=ax.transAxes, ha="center", va="center", fontsize=20, color="red")
    (sr, sc), (tr, tc) = result.params["start"], result.params["goal"]
    ax.plot([sc], [sr], "s", color="#2ca02c", ms=9, label=f"start {sr},{sc}")
    ax.plot([tc], [tr], "*", color="#9467bd", ms=14, label=f"goal {tr},{tc}")
    ax.set_xlim(-0.5, cols - 0.5)
    ax.set_ylim(rows - 0.5, -0.5)
    ax.set_xlabel("col")
    ax.set_ylabel("row")
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.09), ncol=2, fontsize=8, frameon=False)


def draw_convergence(ax, results: list[PlanResult]) -> None:
    """Best length found so far per cycle (the paper's convergence curve), one line per ACO run."""
    drawn = False
    for r in results:
        if r.params.get("algorithm") == "astar" or not r.history:
            continue
        h = np.array([v if v is not None and math.isfinite(v) else np.nan for v in r.history], float)
        colour = GRID_PATH_COLOUR if r.params.get("adaptive", True) else BASIC_COLOUR
        ax.plot(np.arange(1, len(h) + 1), h, "-", color=colour, lw=1.8,
                label=f"{_label(r)}: best {np.nanmin(h) if np.isfinite(h).any() else float('nan'):.2f}"
                      f" at cycle {r.best_iteration + 1}")
        drawn = True
    if not drawn:
        ax.text(0.5, 0.5, "no ACO cycles to show", transform=ax.transAxes, ha="center", va="center")
    else:
        ax.legend(fontsize=9)
    ax.set_xlabel("cycle")
    ax.set_ylabel("best path length so far (cells)")
    ax.set_title("convergence")
    ax.grid(True, alpha=0.3)
