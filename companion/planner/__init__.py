"""Path planning on an occupancy grid: `plan_path` and its result.

The planner is pure: arrays and parameters in, a `PlanResult` out; no I/O, no
logging, no global state. ``algorithm="aco"`` (default) is the adaptive ant
colony of the source paper (`companion.planner.aco`); ``"astar"`` is the exact
search used as its yardstick (`companion.planner.astar`). Both share one move
model and the line-of-sight smoothing (`companion.planner.smoothing`).

Examples
--------
>>> import numpy as np
>>> grid = np.zeros((5, 5), bool); grid[1:4, 2] = True
>>> r = plan_path(grid, (2, 0), (2, 4), ants=10, iterations=20, seed=1)
>>> r.status, r.cells[0], r.cells[-1], round(r.length, 3)
('ok', (2, 0), (2, 4), 6.828)
>>> r.waypoints
[(2, 0), (0, 1), (0, 3), (2, 4)]

(the wall at column 2 forbids the diagonal past its ends: 4 x 1 + 2 x sqrt 2.)
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from companion.grid import Cell, as_grid, check_cell, moves, path_length
from companion.planner import aco
from companion.planner.astar import astar, cost_to_go
from companion.planner.smoothing import smooth_path

__all__ = ["PlanResult", "Reservations", "plan_path", "astar", "cost_to_go", "smooth_path"]

NO_PATH = "no_path"
OK = "ok"


@dataclass(frozen=True, eq=False)
class Reservations:
    """Cells held by other fish over time intervals (fleet clock, seconds), for space-time planning.

    Interval i holds cell ``cells[i]`` (row, col) from ``lo[i]`` to ``hi[i]``:
    arrays, so that a fleet's thousands of intervals are joined and indexed
    without a Python object per interval (`of` takes them one by one). ``t0``
    is when the planning fish leaves its start cell; ``sec_per_cell`` is its
    travel time per cell unit of length (cell size / speed).

    >>> r = Reservations.of([((0, 3), 2.0, 6.0)]) + Reservations.of([((1, 1), 0.0, math.inf)])
    >>> len(r), r.intervals()
    (2, [((0, 3), 2.0, 6.0), ((1, 1), 0.0, inf)])
    """

    cells: np.ndarray = field(default_factory=lambda: np.empty((0, 2), np.int64))
    lo: np.ndarray = field(default_factory=lambda: np.empty(0))
    hi: np.ndarray = field(default_factory=lambda: np.empty(0))
    t0: float = 0.0
    sec_per_cell: float = 1.0
    wait_s: float = 1.0
    max_waits: int = 200

    @classmethod
    def of(cls, intervals, **kw) -> Reservations:
        """From ``(cell, lo, hi)`` triples; ``kw`` sets the other fields."""
        intervals = list(intervals)
        cells = np.array([c for c, _, _ in intervals], np.int64).reshape(-1, 2)
        return cls(cells, np.array([v for _, v, _ in intervals], float),
                   np.array([v for _, _, v in intervals], float), **kw)

    def __len__(self) -> int:
        return len(self.lo)

    @classmethod
    def join(cls, parts, **kw) -> Reservations:
        """All the intervals of the ``parts``; ``kw`` sets the other fields."""
        parts = list(parts)
        return cls(np.concatenate([p.cells for p in parts] + [np.empty((0, 2), np.int64)]),
                   np.concatenate([p.lo for p in parts] + [np.empty(0)]),
                   np.concatenate([p.hi for p in parts] + [np.empty(0)]), **kw)

    def __add__(self, other: Reservations) -> Reservations:
        """Both sets of intervals, with this one's other fields."""
        both = Reservations.join([self, other])
        return replace(self, cells=both.cells, lo=both.lo, hi=both.hi)

    def intervals(self) -> list[tuple[Cell, float, float]]:
        """The ``(cell, lo, hi)`` triples."""
        return [((int(r), int(c)), float(a), float(b)) for (r, c), a, b in zip(self.cells, self.lo, self.hi)]

    def csr(self, shape: tuple[int, int]):
        """(ptr, lo, hi) arrays: the intervals of flat cell i start at lo[ptr[i]:ptr[i+1]], in order, and
        hi[k] is the latest end among the cell's intervals up to k (what `aco.interval_free` searches)."""
        rows, cols = shape
        r, c = self.cells[:, 0], self.cells[:, 1]
        on = (r >= 0) & (r < rows) & (c >= 0) & (c < cols)
        idx, lo, hi = (r * cols + c)[on], self.lo[on], self.hi[on]
        order = np.lexsort((hi, lo, idx))
        idx, lo, hi = idx[order], np.ascontiguousarray(lo[order]), np.ascontiguousarray(hi[order])
        ptr = np.zeros(rows * cols + 1, dtype=np.int64)
        np.cumsum(np.bincount(idx, minlength=rows * cols), out=ptr[1:])
        aco.running_max(ptr, hi)
        return ptr, lo, hi


@dataclass
class PlanResult:
    """What `plan_path` returns; the fields of ``shoal plan --json``.

    ``cells`` is the grid path (start first, goal last; a repeated cell is a
    wait), ``length`` its length in cell units (waits count 0), ``waypoints``
    the smoothed path, ``history`` the best length after each cycle run
    (fewer than ``iterations`` when the colony gave up: `aco.GIVE_UP_CYCLES`),
    ``elapsed_s`` the planning time only. ``times`` (space-time mode) gives the
    fleet-clock second at which each cell is entered.
    """

    status: str
    cells: list[Cell]
    length: float
    waypoints: list[Cell]
    smoothed_length: float
    best_iteration: int
    history: list[float]
    elapsed_s: float
    rho_final: float
    params: dict = field(default_factory=dict)
    times: list[float] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return self.status == OK

    def to_json(self) -> dict:
        d = asdict(self)
        d["cells"] = [list(c) for c in self.cells]
        d["waypoints"] = [list(c) for c in self.waypoints]
        d["history"] = [h if math.isfinite(h) else None for h in self.history]
        for key in ("length", "smoothed_length"):
            if not math.isfinite(d[key]):
                d[key] = None
        d.update(d.pop("params"))
        return d


def plan_path(
    grid,
    start,
    goal,
    *,
    ants: int = 50,
    iterations: int = 100,
    alpha: float = 1.0,
    beta: float = 5.0,
    rho: float = 0.5,
    rho_min: float = 0.1,
    q: float = 1.0,
    stall: int = 1,
    patience: int = 0,
    adaptive: bool = True,
    connectivity: int = 8,
    heuristic: str = "progress",
    tau0: float = 1.0,
    seed: int | None = None,
    algorithm: str = "aco",
    reservations: Reservations | None = None,
    smooth: bool = True,
) -> PlanResult:
    """Plan a path from ``start`` to ``goal`` on an occupancy grid.

    Parameters
    ----------
    grid : 2-D bool array
        True = blocked.
    start, goal : (row, col)
        0-based cells, row 0 at the north edge.
    ants, iterations : int
        Colony size m and number of cycles Nmax (paper: 50 and 100).
    alpha, beta : float
        Weights of pheromone tau and heuristic eta in the transition rule.
    rho, rho_min : float
        Initial and minimum evaporation rate; ``stall`` is the number of cycles
        without improvement after which ``rho <- max(0.95 rho, rho_min)``.
    patience : int
        Stop before ``iterations`` once the best has not improved for this
        many cycles in a row (0, the paper's rule: run every cycle).
    q : float
        Pheromone deposit constant Q (``dtau = Q / L_k``).
    adaptive : bool
        False gives basic ACO (constant rho, no elitist deposit).
    connectivity : 4 or 8
    heuristic : "goal", "progress", "euclid" or "paper"
        See `companion.planner.aco.heuristic_arrays`.
    seed : int, optional
        Random seed; the same seed gives the same path. None draws one (it is
        reported in the result's params).
    algorithm : "aco" or "astar"
    reservations : Reservations, optional
        Other fish's timed cells: plan in space-time (ACO only).
    smooth : bool
        Shortcut the grid path into waypoints (without reservations only:
        with reservations the waypoints are the cells where the path turns or
        waits, so the timing stays that of the grid path).

    Returns
    -------
    PlanResult
        status "ok", or "no_path" (empty cells, infinite length) when no path exists
        or no ant found one.

    Raises
    ------
    ValueError
        If the grid is not 2-D, start or goal is off the grid or blocked, or a
        parameter is out of range.
    """
    blocked = as_grid(grid)
    start = check_cell(blocked, start, "start")
    goal = check_cell(blocked, goal, "goal")
    move_arr = moves(connectivity)
    _check_params(ants, iterations, alpha, beta, rho, rho_min, q, stall, algorithm, patience)
    if seed is None:
        seed = int(np.random.default_rng().integers(2**31 - 1))
    params = dict(
        algorithm=algorithm, ants=ants, iterations=iterations, alpha=alpha, beta=beta,
        rho=rho, rho_min=rho_min, q=q, stall=stall, patience=patience, adaptive=adaptive,
        connectivity=connectivity, heuristic=heuristic, seed=seed, start=list(start), goal=list(goal),
    )
    t_start = time.perf_counter()
    if algorithm == "astar":
        cells, _ = astar(blocked, start, goal, connectivity)
        times, history, best_it, rho_final = [], [], 0, rho
    else:
        cells, times, history, best_it, rho_final = _run_colony(
            blocked, start, goal, move_arr, ants, iterations, alpha, beta, rho, rho_min,
            q, stall, patience, adaptive, heuristic, tau0, seed, reservations,
        )
    if not cells:
        return PlanResult(NO_PATH, [], math.inf, [], math.inf, best_it, history,
                          time.perf_counter() - t_start, rho_final, params, [])
    if reservations is None and smooth:
        waypoints = smooth_path(blocked, cells)
    else:
        waypoints = _turn_points(cells)
    elapsed = time.perf_counter() - t_start
    return PlanResult(OK, cells, path_length(cells), waypoints, path_length(waypoints),
                      best_it, history, elapsed, rho_final, params, times)


def _run_colony(blocked, start, goal, move_arr, ants, iterations, alpha, beta, rho, rho_min,
                q, stall, patience, adaptive, heuristic, tau0, seed, reservations):
    rows, cols = blocked.shape
    dist = cost_to_go(blocked, goal, len(move_arr)) if heuristic in ("goal", "progress") else None
    if dist is not None and not np.isfinite(dist[start]):
        return [], [], [math.inf] * iterations, -1, rho  # enclosed: no ant can succeed
    eta_b = aco.heuristic_arrays(heuristic, blocked, goal, dist, move_arr, beta)
    res = Reservations() if reservations is None else reservations
    ptr, lo, hi = res.csr(blocked.shape)
    path, times, _, history, best_it, rho_final = aco.colony(
        blocked, move_arr, start[0] * cols + start[1], goal[0] * cols + goal[1],
        eta_b, ants, iterations, float(alpha), float(rho), float(rho_min),
        float(q), stall, adaptive, float(tau0), seed, ptr, lo, hi,
        float(res.t0), float(res.sec_per_cell), float(res.wait_s), 0 if reservations is None else res.max_waits,
        _walk_cap(dist, start, reservations), patience,
    )
    cells = [divmod(int(v), cols) for v in path]
    return cells, [] if reservations is None else [float(t) for t in times], history.tolist(), int(best_it), float(rho_final)


def _walk_cap(dist, start, reservations) -> int:
    """The most steps an ant may take (moves, backtracks and waits), `aco.WALK_CAP_FACTOR` x the
    shortest distance past the waits it may make; without reservations, or with no distance
    field, the dead-end rule alone bounds the walk."""
    if reservations is None or dist is None:
        return aco.NO_WALK_CAP
    return int(aco.WALK_CAP_FACTOR * dist[start]) + reservations.max_waits + aco.WALK_CAP_SLACK


def _turn_points(cells: list[Cell]) -> list[Cell]:
    """Start, goal, and every cell where the direction changes or the path waits."""
    if len(cells) <= 2:
        return list(cells)
    out = [cells[0]]
    for prev, cur, nxt in zip(cells, cells[1:], cells[2:]):
        d1 = (cur[0] - prev[0], cur[1] - prev[1])
        d2 = (nxt[0] - cur[0], nxt[1] - cur[1])
        if d1 != d2 and out[-1] != cur:
            out.append(cur)
    out.append(cells[-1])
    return out


def _check_params(ants, iterations, alpha, beta, rho, rho_min, q, stall, algorithm, patience):
    if algorithm not in ("aco", "astar"):
        raise ValueError(f"algorithm must be 'aco' or 'astar', not {algorithm!r}")
    if ants < 1 or iterations < 1:
        raise ValueError(f"ants and iterations must be >= 1 (got ants={ants}, iterations={iterations})")
    if not (0.0 <= rho_min <= rho < 1.0):
        raise ValueError(f"need 0 <= rho_min <= rho < 1 (got rho={rho}, rho_min={rho_min})")
    if alpha < 0 or beta < 0 or q <= 0 or stall < 1:
        raise ValueError(f"need alpha, beta >= 0, q > 0, stall >= 1 (got {alpha}, {beta}, {q}, {stall})")
    if patience < 0:
        raise ValueError(f"patience must be >= 0 (0: run every cycle), not {patience}")
