"""plan_path (adaptive/basic ACO and A*): path validity, exact optima, seeds, no-path, bad input, space-time mode."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from companion.grid import load_map, path_length, random_grid, step_allowed
from companion.planner import PlanResult, Reservations, astar, cost_to_go, plan_path

SQRT2 = math.sqrt(2.0)
HEURISTICS = ("progress", "goal", "euclid", "paper")
FAST = dict(ants=6, iterations=6)  # small colonies: these tests check properties, not quality

# numba-compiled kernels: the first example may load the cache, so no per-example deadline
PROPERTY = settings(deadline=None, max_examples=40, derandomize=True, suppress_health_check=[HealthCheck.too_slow])


@st.composite
def grid_case(draw, max_side=12):
    """A seeded random grid with two distinct free cells (start, goal)."""
    rows = draw(st.integers(2, max_side))
    cols = draw(st.integers(2, max_side))
    density = draw(st.sampled_from([0.0, 0.15, 0.3, 0.45]))
    grid = random_grid(rows, cols, density, np.random.default_rng(draw(st.integers(0, 2**32 - 1))))
    free = [tuple(int(v) for v in rc) for rc in np.argwhere(~grid)]
    if len(free) < 2:
        grid[0, 0] = grid[-1, -1] = False
        free = [(0, 0), (rows - 1, cols - 1)]
    i, j = draw(st.lists(st.integers(0, len(free) - 1), min_size=2, max_size=2, unique=True))
    return grid, free[i], free[j]


def assert_valid_path(grid, r: PlanResult, start, goal, connectivity=8):
    """Connected by legal single steps (no corner cuts), on free cells, start to goal, length = sum of steps."""
    assert r.status == "ok"
    assert r.cells[0] == tuple(start) and r.cells[-1] == tuple(goal)
    for a, b in zip(r.cells, r.cells[1:]):
        assert step_allowed(grid, a, b), f"illegal step {a} -> {b}"
        if connectivity == 4:
            assert abs(a[0] - b[0]) + abs(a[1] - b[1]) == 1, f"diagonal step {a} -> {b} in 4-connected mode"
    assert all(not grid[c] for c in r.cells)
    assert len(set(r.cells)) == len(r.cells), "a planned path visits no cell twice"
    assert r.length == pytest.approx(path_length(r.cells), abs=1e-9)
    assert r.waypoints[0] == tuple(start) and r.waypoints[-1] == tuple(goal)


# --------------------------------------------------------------------------
# A*: exact optima on grids a reader can check by hand
# --------------------------------------------------------------------------


def _grid(rows: list[str]) -> np.ndarray:
    return np.array([[ch == "#" for ch in row] for row in rows])


@pytest.mark.parametrize(
    "rows, start, goal, connectivity, expected",
    [
        (["....."] * 5, (0, 0), (4, 4), 8, 4 * SQRT2),  # straight diagonal
        (["....."] * 5, (0, 0), (4, 4), 4, 8.0),  # Manhattan
        (["....."] * 3, (0, 0), (2, 4), 8, 2 * SQRT2 + 2),  # octile: 2 diagonals + 2 straight
        ([".#", ".."], (0, 0), (1, 1), 8, 2.0),  # no corner cut past (0, 1)
        # under the wall: (3, 2) is entered and left orthogonally, so 1 diagonal + 2 down on each side + 2 across
        (["..#..", "..#..", "..#..", "....."], (0, 0), (0, 4), 8, 6 + 2 * SQRT2),
        ([".#.", ".#.", "..."], (0, 0), (0, 2), 8, 6.0),  # no diagonal past the wall's foot: 6 straight steps
        (["....", "###.", "...."], (0, 0), (2, 0), 8, 8.0),  # round the end of a wall, orthogonally
        ([".........."], (0, 2), (0, 9), 8, 7.0),
        (["..", ".."], (1, 1), (1, 1), 8, 0.0),  # start == goal
    ],
)
def test_astar_exact_costs(rows, start, goal, connectivity, expected):
    grid = _grid(rows)
    cells, length = astar(grid, start, goal, connectivity)
    assert length == pytest.approx(expected, abs=1e-12)
    assert cells[0] == start and cells[-1] == goal
    assert path_length(cells) == pytest.approx(expected, abs=1e-12)


def test_astar_unreachable_goal():
    grid = _grid(["..#..", "###..", "....."])
    assert astar(grid, (0, 0), (2, 4)) == ([], math.inf)


def test_cost_to_go_field_hand_case():
    grid = _grid(["...", ".#.", "..."])
    d = cost_to_go(grid, (0, 0))
    expected = [[0, 1, 2], [1, math.inf, 3], [2, 3, 4]]
    assert d.tolist() == expected  # no diagonal around the centre block, so (2, 2) is 4 away


# --------------------------------------------------------------------------
# ACO: properties of every returned path
# --------------------------------------------------------------------------


@PROPERTY
@given(case=grid_case(), heuristic=st.sampled_from(HEURISTICS), seed=st.integers(0, 10_000))
def test_aco_paths_are_valid_and_never_shorter_than_optimal(case, heuristic, seed):
    grid, start, goal = case
    r = plan_path(grid, start, goal, heuristic=heuristic, seed=seed, **FAST)
    _, optimal = astar(grid, start, goal)
    if math.isinf(optimal):
        assert r.status == "no_path" and r.cells == [] and math.isinf(r.length)
        return
    # every ant's walk is a depth-first search with backtracking, so it reaches a reachable goal
    assert_valid_path(grid, r, start, goal)
    assert r.length >= optimal - 1e-9
    assert r.smoothed_length <= r.length + 1e-9


@PROPERTY
@given(case=grid_case(), adaptive=st.booleans(), seed=st.integers(0, 10_000))
def test_history_is_best_so_far(case, adaptive, seed):
    grid, start, goal = case
    r = plan_path(grid, start, goal, adaptive=adaptive, seed=seed, ants=4, iterations=8)
    assert len(r.history) == 8
    assert all(b <= a for a, b in zip(r.history, r.history[1:]))
    if r.ok:
        assert r.history[-1] == pytest.approx(r.length)
        assert r.history[r.best_iteration] == pytest.approx(r.length)
        if r.best_iteration > 0:
            assert r.history[r.best_iteration - 1] > r.length


@PROPERTY
@given(case=grid_case(), seed=st.integers(0, 10_000))
def test_four_connected_paths_use_orthogonal_steps(case, seed):
    grid, start, goal = case
    r = plan_path(grid, start, goal, connectivity=4, seed=seed, **FAST)
    _, optimal = astar(grid, start, goal, connectivity=4)
    if math.isinf(optimal):
        assert r.status == "no_path"
        return
    assert_valid_path(grid, r, start, goal, connectivity=4)
    assert r.length >= optimal - 1e-9


@PROPERTY
@given(case=grid_case(), seed=st.integers(0, 10_000), adaptive=st.booleans())
def test_same_seed_same_path(case, seed, adaptive):
    grid, start, goal = case
    a = plan_path(grid, start, goal, seed=seed, adaptive=adaptive, **FAST)
    b = plan_path(grid, start, goal, seed=seed, adaptive=adaptive, **FAST)
    assert a.cells == b.cells and a.history == b.history and a.best_iteration == b.best_iteration


@PROPERTY
@given(case=grid_case(), seed=st.integers(0, 10_000), adaptive=st.booleans(), patience=st.integers(1, 4))
def test_patience_stops_the_same_run_once_the_best_has_stood_that_many_cycles(case, seed, adaptive, patience):
    grid, start, goal = case
    full = plan_path(grid, start, goal, seed=seed, adaptive=adaptive, ants=4, iterations=12)
    short = plan_path(grid, start, goal, seed=seed, adaptive=adaptive, ants=4, iterations=12, patience=patience)
    n = len(short.history)
    assert short.history == full.history[:n]  # the same cycles, cut short
    if not full.ok:
        assert short.status == "no_path" and short.history == full.history
        return
    assert n == min(short.best_iteration + patience + 1, 12)
    assert all(h == short.length for h in short.history[short.best_iteration:])
    if full.best_iteration < n:  # the full run found nothing better after the cut
        assert (short.cells, short.best_iteration) == (full.cells, full.best_iteration)
    else:
        assert n == short.best_iteration + patience + 1 and short.length > full.length


@PROPERTY
@given(case=grid_case(), connectivity=st.sampled_from([4, 8]))
def test_astar_algorithm_option_is_optimal(case, connectivity):
    grid, start, goal = case
    r = plan_path(grid, start, goal, algorithm="astar", connectivity=connectivity)
    d = cost_to_go(grid, goal, connectivity)[start]
    if math.isinf(d):
        assert r.status == "no_path"
    else:
        assert_valid_path(grid, r, start, goal, connectivity)
        assert r.length == pytest.approx(d)


def test_paper_setting_finds_the_optimum_on_an_open_grid():
    r = plan_path(np.zeros((30, 30), bool), (0, 0), (29, 29), seed=0)
    assert r.status == "ok" and r.length == pytest.approx(29 * SQRT2)
    assert r.waypoints == [(0, 0), (29, 29)] and r.smoothed_length == pytest.approx(29 * SQRT2)


def test_maze_map_is_solved_optimally():
    grid = load_map("config/maps/maze31.map")
    r = plan_path(grid, (1, 1), (29, 29), ants=10, iterations=10, seed=1)
    _, optimal = astar(grid, (1, 1), (29, 29))
    assert_valid_path(grid, r, (1, 1), (29, 29))
    assert r.length == pytest.approx(optimal)  # a perfect maze has one simple path


def test_start_equals_goal():
    r = plan_path(np.zeros((3, 3), bool), (1, 1), (1, 1), seed=0, **FAST)
    assert r.status == "ok" and r.cells == [(1, 1)] and r.length == 0.0 and r.waypoints == [(1, 1)]


# --------------------------------------------------------------------------
# No path: a status, not an exception or a hang
# --------------------------------------------------------------------------


@pytest.mark.parametrize("heuristic", HEURISTICS)
@pytest.mark.parametrize("adaptive", [True, False])
def test_enclosed_goal_is_no_path(heuristic, adaptive):
    grid = load_map("config/maps/enclosed10.map")  # goal (7, 7) walled in by row 5 and column 5
    r = plan_path(grid, (0, 0), (7, 7), heuristic=heuristic, adaptive=adaptive, ants=5, iterations=3, seed=0)
    assert r.status == "no_path" and not r.ok
    assert r.cells == [] and r.waypoints == [] and r.best_iteration == -1
    assert math.isinf(r.length) and math.isinf(r.smoothed_length)
    assert len(r.history) == 3 and all(math.isinf(h) for h in r.history)
    d = r.to_json()
    assert d["status"] == "no_path" and d["length"] is None and d["history"] == [None] * 3
    json.dumps(d, allow_nan=False)


def test_enclosed_goal_astar_is_no_path():
    r = plan_path(load_map("config/maps/enclosed10.map"), (0, 0), (7, 7), algorithm="astar")
    assert r.status == "no_path" and r.cells == []


# --------------------------------------------------------------------------
# Bad input: ValueError naming the problem
# --------------------------------------------------------------------------

OPEN = np.zeros((5, 5), bool)
WALLED = OPEN.copy()
WALLED[2, 2] = True


@pytest.mark.parametrize(
    "grid, start, goal, kwargs, words",
    [
        (WALLED, (2, 2), (0, 0), {}, ["start (2, 2)", "blocked"]),
        (WALLED, (0, 0), (2, 2), {}, ["goal (2, 2)", "blocked"]),
        (OPEN, (5, 0), (0, 0), {}, ["start (5, 0)", "off the 5 x 5 grid"]),
        (OPEN, (0, 0), (0, -1), {}, ["goal (0, -1)", "off the 5 x 5 grid"]),
        (OPEN, (0,), (0, 0), {}, ["start", "(row, col) pair"]),
        (np.zeros(5, bool), (0, 0), (0, 1), {}, ["2-D", "(5,)"]),
        (np.zeros((2, 2, 2), bool), (0, 0), (0, 1), {}, ["2-D", "(2, 2, 2)"]),
        (np.zeros((0, 4), bool), (0, 0), (0, 1), {}, ["non-empty", "(0, 4)"]),
        (OPEN, (0, 0), (4, 4), {"ants": 0}, ["ants=0"]),
        (OPEN, (0, 0), (4, 4), {"iterations": 0}, ["iterations=0"]),
        (OPEN, (0, 0), (4, 4), {"patience": -1}, ["patience", "-1"]),
        (OPEN, (0, 0), (4, 4), {"rho_min": 0.9}, ["rho_min", "0.9"]),
        (OPEN, (0, 0), (4, 4), {"connectivity": 6}, ["connectivity", "6"]),
        (OPEN, (0, 0), (4, 4), {"algorithm": "dijkstra"}, ["algorithm", "'dijkstra'"]),
        (OPEN, (0, 0), (4, 4), {"heuristic": "manhattan"}, ["heuristic", "'manhattan'"]),
    ],
)
def test_bad_input_is_value_error_naming_it(grid, start, goal, kwargs, words):
    with pytest.raises(ValueError) as err:
        plan_path(grid, start, goal, seed=0, **FAST | kwargs)
    for w in words:
        assert w in str(err.value)


# --------------------------------------------------------------------------
# Result JSON (shoal plan --json)
# --------------------------------------------------------------------------


def test_to_json_fields():
    r = plan_path(WALLED, (2, 0), (2, 4), seed=3, ants=5, iterations=4)
    d = json.loads(json.dumps(r.to_json(), allow_nan=False))
    for key in ("cells", "length", "waypoints", "smoothed_length", "best_iteration", "history",
                "elapsed_s", "status", "ants", "iterations", "alpha", "beta", "rho_min", "adaptive", "seed"):
        assert key in d, key
    assert d["status"] == "ok" and d["cells"][0] == [2, 0] and d["cells"][-1] == [2, 4]
    assert d["ants"] == 5 and d["iterations"] == 4 and d["seed"] == 3 and len(d["history"]) == 4
    assert d["length"] == pytest.approx(2 + 2 * SQRT2)  # round the single block


def test_seed_none_is_drawn_and_reported():
    r = plan_path(OPEN, (0, 0), (4, 4), seed=None, **FAST)
    again = plan_path(OPEN, (0, 0), (4, 4), seed=r.params["seed"], **FAST)
    assert isinstance(r.params["seed"], int) and again.cells == r.cells


# --------------------------------------------------------------------------
# Space-time mode: reservations of other fish
# --------------------------------------------------------------------------


def assert_respects(r: PlanResult, res: Reservations):
    """Each cell i is held from times[i] to times[i+1] (the goal forever); no overlap with a reservation."""
    assert len(r.times) == len(r.cells)
    assert r.times[0] == res.t0
    for i, (cell, t_in) in enumerate(zip(r.cells, r.times)):
        t_out = r.times[i + 1] if i + 1 < len(r.cells) else math.inf
        assert t_out >= t_in
        for rc, lo, hi in res.intervals():
            if rc == cell:
                assert t_out < lo or t_in > hi, f"{cell} held [{t_in}, {t_out}] overlaps reservation [{lo}, {hi}]"
    for i in range(1, len(r.cells)):
        dt = r.times[i] - r.times[i - 1]
        step = path_length(r.cells[i - 1 : i + 1]) * res.sec_per_cell
        assert dt == pytest.approx(step if step > 0 else res.wait_s)


CORRIDOR = np.zeros((1, 7), bool)


def test_a_colony_whose_ants_never_reach_the_goal_gives_up_after_its_first_cycles():
    from companion.planner.aco import GIVE_UP_CYCLES

    res = Reservations.of((((0, 3), 0.0, math.inf),), t0=0.0, sec_per_cell=1.0, wait_s=1.0)  # held for good
    r = plan_path(CORRIDOR, (0, 0), (0, 6), reservations=res, seed=0, ants=5, iterations=3 * GIVE_UP_CYCLES)
    assert r.status == "no_path" and len(r.history) == GIVE_UP_CYCLES and all(math.isinf(h) for h in r.history)
    open_way = plan_path(CORRIDOR, (0, 0), (0, 6), reservations=Reservations(), seed=0, ants=5,
                         iterations=3 * GIVE_UP_CYCLES)
    assert open_way.status == "ok" and len(open_way.history) == 3 * GIVE_UP_CYCLES


def test_corridor_cell_reserved_makes_the_fish_wait():
    res = Reservations.of((((0, 3), 2.0, 6.0),), t0=0.0, sec_per_cell=1.0, wait_s=1.0)
    r = plan_path(CORRIDOR, (0, 0), (0, 6), reservations=res, seed=0, **FAST)
    assert r.status == "ok"
    assert_respects(r, res)
    distinct = [c for i, c in enumerate(r.cells) if i == 0 or c != r.cells[i - 1]]
    assert distinct == [(0, c) for c in range(7)]  # the only way: along the corridor
    assert r.times[r.cells.index((0, 3))] > 6.0  # entered (0, 3) after the other fish left it
    assert len(r.cells) > 7  # so it waited somewhere before
    assert r.length == pytest.approx(6.0)  # waits have no length
    assert (0, 2) in r.waypoints  # the waiting cell is a waypoint


def test_reserved_cell_in_open_water_is_avoided_or_waited_for():
    grid = np.zeros((3, 7), bool)
    res = Reservations.of((((1, 3), 0.0, 50.0), ((1, 2), 1.0, 3.0)), t0=0.0)
    for seed in range(5):
        r = plan_path(grid, (1, 0), (1, 6), reservations=res, seed=seed, ants=10, iterations=10)
        assert r.status == "ok"
        assert_respects(r, res)
        assert (1, 3) not in r.cells


def test_diagonal_step_past_a_reserved_side_cell_is_not_taken():
    # the only short way from (0, 0) to (1, 1) is the diagonal; (0, 1) is held while the fish would
    # pass the corner it shares with it, so the fish must wait for it (or go round by (1, 0), also held)
    grid = np.zeros((2, 2), bool)
    res = Reservations.of((((0, 1), 0.0, 5.0), ((1, 0), 0.0, 5.0)), t0=0.0, sec_per_cell=1.0, wait_s=1.0)
    for seed in range(5):
        r = plan_path(grid, (0, 0), (1, 1), reservations=res, seed=seed, **FAST)
        assert r.status == "ok"
        assert_respects(r, res)
        i = r.cells.index((1, 1))
        assert r.cells[:i] == [(0, 0)] * i and r.times[i - 1] > 5.0  # waited at the start, then went
    free = plan_path(grid, (0, 0), (1, 1), reservations=Reservations.of((((0, 1), 10.0, 15.0),)), seed=0, **FAST)
    assert free.cells == [(0, 0), (1, 1)] and free.times == [0.0, pytest.approx(math.sqrt(2))]


def test_reserved_goal_after_arrival_is_respected():
    # alone the fish would reach (0, 6) at t = 6 and stay; the goal is someone else's during [20, 25]
    res = Reservations.of((((0, 6), 20.0, 25.0),), t0=0.0)
    r = plan_path(CORRIDOR, (0, 0), (0, 6), reservations=res, seed=0, **FAST)
    assert r.status == "ok"
    assert_respects(r, res)
    assert r.times[-1] > 25.0 and r.cells[-1] == (0, 6)


def test_unreachable_in_time_is_no_path():
    # the goal is reserved forever and there is no other way
    res = Reservations.of((((0, 6), 0.0, math.inf),), t0=0.0, max_waits=20)
    r = plan_path(CORRIDOR, (0, 0), (0, 6), reservations=res, seed=0, **FAST)
    assert r.status == "no_path" and r.cells == []


def test_reservations_on_another_time_change_nothing():
    res = Reservations.of((((0, 3), 100.0, 110.0),), t0=0.0)
    r = plan_path(CORRIDOR, (0, 0), (0, 6), reservations=res, seed=0, **FAST)
    assert r.cells == [(0, c) for c in range(7)]
    assert r.times == [float(c) for c in range(7)]


def u_bend(depth: int) -> np.ndarray:
    """Start (0, 0) and goal (0, 2) either side of (0, 1); the way round goes down to row ``depth`` and back up."""
    grid = np.ones((depth + 1, 3), bool)
    grid[:, 0] = grid[:, 2] = grid[depth, :] = grid[0, 1] = False
    return grid


def test_a_space_time_walk_is_dropped_past_its_cap_of_steps():
    from companion.planner.aco import WALK_CAP_FACTOR, WALK_CAP_SLACK

    held = Reservations.of((((0, 1), 0.0, math.inf),), t0=0.0, max_waits=0)  # the short way is held for good
    cap = WALK_CAP_FACTOR * 2 + WALK_CAP_SLACK  # 24 steps: the shortest distance is 2
    short = plan_path(u_bend(8), (0, 0), (0, 2), reservations=held, seed=0, **FAST)
    assert short.status == "ok" and len(short.cells) - 1 <= cap and (8, 1) in short.cells
    long = u_bend(16)
    assert plan_path(long, (0, 0), (0, 2), seed=0, **FAST).cells == [(0, 0), (0, 1), (0, 2)]
    assert plan_path(long, (0, 0), (0, 2), reservations=held, seed=0, **FAST).status == "no_path"
    walled = long.copy()
    walled[0, 1] = True
    assert len(astar(walled, (0, 0), (0, 2))[0]) - 1 > cap  # the way round takes more steps than the cap
