"""Planning a fish's route with fallbacks: the most careful plan first, one precaution dropped at a time.

1. a berth of a cell round obstacles found in the last `RECENT_OBSTACLE_S`
   (a new one may be moving) and round moving obstacles' predicted ways;
2. without the berth round new obstacles;
3. moving obstacles only in the cells they are predicted in
   (`WorldView.tight_prediction`): a fish already close must still get away;
4. without moving obstacles (the plan is then not checked against them until
   the map changes).

Each step runs the planner on the same start and goal with the fleet's
reservations; the first that finds a path is the plan. A fish would rather
drop a precaution than hold with no path.
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np

from companion.fleet import reservations_for
from companion.grid import Cell
from companion.planner import PlanResult, Reservations, plan_path
from companion.world import WorldView

log = logging.getLogger("shoal.companion")

RECENT_OBSTACLE_S = 10.0  # fleet-clock seconds a newly seen obstacle keeps a one-cell berth


@dataclasses.dataclass(frozen=True)
class Routing:
    """A planning outcome: the result (None: the planner refused the inputs) and whether the
    route keeps out of moving obstacles' predicted cells."""

    result: PlanResult | None
    round_moving: bool


@dataclasses.dataclass(frozen=True)
class RouteInputs:
    """Everything one planning needs, taken from the fish's world at once (`route_inputs`): the
    attempts (a grid the planner owns, and the reservations), in order, from start to goal."""

    start: Cell
    goal: Cell
    attempts: tuple[tuple[np.ndarray, Reservations], ...]


def route_inputs(world: WorldView, start: Cell, goal: Cell, t0: float, respected, sec_per_cell: float,
                 margin_s: float, log: logging.Logger | logging.LoggerAdapter = log,
                 keep_off: frozenset[Cell] = frozenset()) -> RouteInputs:
    """The attempts for a route from ``start`` to ``goal`` leaving at fleet time ``t0``, round the
    ``respected`` plans and off the ``keep_off`` cells (every attempt); what it sees of moving
    obstacles goes to ``log``. Reads the world, so it runs on the fish's own thread; `solve` may then
    run anywhere while the world changes."""
    fleet = reservations_for(respected, t0, sec_per_cell, margin_s, wait_s=sec_per_cell)
    obstacles = world.moving_obstacles(t0)
    for ob in obstacles:
        log.info("moving obstacle near [%d, %d] at (%.2f, %.2f) cells/s: %s", *ob.rc, *ob.velocity,
                 "reserving its way" if ob.heading_known else "its way not known yet")
    wide = fleet + Reservations.of(world.predicted_reservations(t0, obstacles=obstacles))
    tight = fleet + Reservations.of(world.tight_prediction(t0, obstacles=obstacles))
    attempts = [(world.planning_grid(t0, RECENT_OBSTACLE_S, berth=1), wide),
                (world.blocked.copy(), wide), (world.blocked.copy(), tight), (world.blocked.copy(), fleet)]
    goal_blocked = world.blocked[goal]
    off = tuple(zip(*[c for c in keep_off if world.spec.contains(c)])) if keep_off else ()
    for grid, _ in attempts:
        if off:
            grid[off] = True
        grid[start] = False  # the fish is here, whatever the evidence says
        grid[goal] = goal_blocked
    return RouteInputs(start, goal, tuple(attempts))


def solve(inputs: RouteInputs, planner_kwargs: dict, log: logging.Logger | logging.LoggerAdapter = log) -> Routing:
    """Run the planner on each attempt in turn; the first that finds a path is the plan. Why it cannot
    plan goes to ``log``."""
    result = None
    for k, (grid, res) in enumerate(inputs.attempts):
        try:
            result = plan_path(grid, inputs.start, inputs.goal, **planner_kwargs, reservations=res if len(res) else None)
        except ValueError as exc:
            log.error("cannot plan: %s", exc)
            return Routing(None, True)
        if result.ok:
            break
    return Routing(result, k < len(inputs.attempts) - 1)


def plan_route(world: WorldView, start: Cell, goal: Cell, t0: float, respected, planner_kwargs: dict,
               sec_per_cell: float, margin_s: float, log: logging.Logger | logging.LoggerAdapter = log,
               keep_off: frozenset[Cell] = frozenset()) -> Routing:
    """`route_inputs` then `solve`, in one go."""
    return solve(route_inputs(world, start, goal, t0, respected, sec_per_cell, margin_s, log, keep_off),
                 planner_kwargs, log)
