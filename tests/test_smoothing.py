"""Line-of-sight smoothing: supercover segments, never through or between blocked cells, never longer."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from companion.grid import path_length, random_grid
from companion.planner import astar, plan_path
from companion.planner.smoothing import line_of_sight, segment_cells, smooth_path

PROPERTY = settings(deadline=None, max_examples=50, derandomize=True, suppress_health_check=[HealthCheck.too_slow])

cells = st.tuples(st.integers(-20, 20), st.integers(-20, 20))


# --------------------------------------------------------------------------
# segment_cells: the supercover of the segment between two cell centres
# --------------------------------------------------------------------------


def test_segment_cells_hand_cases():
    assert segment_cells((2, 2), (2, 2)) == [(2, 2)]
    assert segment_cells((0, 0), (0, 3)) == [(0, 0), (0, 1), (0, 2), (0, 3)]
    assert segment_cells((3, 1), (0, 1)) == [(3, 1), (2, 1), (1, 1), (0, 1)]
    # the diagonal passes exactly through corners, so both side cells of each corner are touched
    assert segment_cells((0, 0), (2, 2)) == [(0, 0), (1, 0), (0, 1), (1, 1), (2, 1), (1, 2), (2, 2)]
    # (0, 0) to (1, 4): the row boundary is crossed half way, in the interior of column 2
    assert segment_cells((0, 0), (1, 4)) == [(0, 0), (0, 1), (0, 2), (1, 2), (1, 3), (1, 4)]


@PROPERTY
@given(a=cells, b=cells)
def test_segment_cells_ends_and_adjacency(a, b):
    seg = segment_cells(a, b)
    assert seg[0] == a and seg[-1] == b
    assert len(set(seg)) == len(seg)
    for p, q in zip(seg, seg[1:]):
        assert max(abs(p[0] - q[0]), abs(p[1] - q[1])) == 1


@PROPERTY
@given(a=cells, b=cells)
def test_segment_cells_is_symmetric(a, b):
    assert set(segment_cells(a, b)) == set(segment_cells(b, a))


@PROPERTY
@given(a=cells, b=cells)
def test_segment_cells_covers_every_point_of_the_segment(a, b):
    """Sample the segment densely: the cell holding each sample (either cell, on a boundary) is in the cover."""
    cover = set(segment_cells(a, b))
    for t in np.linspace(0.0, 1.0, 801):
        r = a[0] + t * (b[0] - a[0]) + 0.5  # cell k spans [k, k + 1) in these shifted coordinates
        c = a[1] + t * (b[1] - a[1]) + 0.5
        rows = {math.floor(r)} | ({round(r) - 1, round(r)} if abs(r - round(r)) < 1e-9 else set())
        cols = {math.floor(c)} | ({round(c) - 1, round(c)} if abs(c - round(c)) < 1e-9 else set())
        for rr in rows:
            for cc in cols:
                assert (rr, cc) in cover, f"point {t:.4f} of {a}->{b} lies in {(rr, cc)}, not in the cover"


def test_line_of_sight_never_squeezes_between_corner_cells():
    g = np.zeros((3, 3), bool)
    assert line_of_sight(g, (0, 0), (2, 2))
    g[0, 1] = True  # one cell at the corner the diagonal passes through
    assert not line_of_sight(g, (0, 0), (2, 2))
    assert not line_of_sight(g, (0, 0), (1, 1))
    g = np.zeros((3, 3), bool)
    g[1, 0] = g[0, 1] = True  # two blocked cells meeting diagonally
    assert not line_of_sight(g, (0, 0), (1, 1))


def test_line_of_sight_off_the_grid_is_blocked():
    assert not line_of_sight(np.zeros((2, 2), bool), (0, 0), (0, 2))


# --------------------------------------------------------------------------
# smooth_path
# --------------------------------------------------------------------------


def test_smooth_path_hand_cases():
    g = np.zeros((5, 5), bool)
    g[1:4, 2] = True
    cells, _ = astar(g, (2, 0), (2, 4))
    wp = smooth_path(g, cells)
    assert wp[0] == (2, 0) and wp[-1] == (2, 4)
    # round the wall at column 2, above or below (both are optimal): two 1-by-2 diagonals and a straight
    assert wp in ([(2, 0), (0, 1), (0, 3), (2, 4)], [(2, 0), (4, 1), (4, 3), (2, 4)])
    assert path_length(wp) == pytest.approx(2 * math.sqrt(5) + 2)
    assert smooth_path(g, [(0, 0)]) == [(0, 0)]
    assert smooth_path(g, [(0, 0), (0, 1)]) == [(0, 0), (0, 1)]


def _assert_smoothing_properties(grid, cells):
    wp = smooth_path(grid, cells)
    assert wp[0] == cells[0] and wp[-1] == cells[-1]
    # waypoints are a subsequence of the path
    it = iter(cells)
    assert all(any(w == c for c in it) for w in wp)
    for a, b in zip(wp, wp[1:]):
        for cell in segment_cells(a, b):
            assert not grid[cell], f"segment {a}->{b} touches blocked {cell}"
    assert path_length(wp) <= path_length(cells) + 1e-9


@st.composite
def planned(draw):
    rows, cols = draw(st.integers(2, 16)), draw(st.integers(2, 16))
    density = draw(st.sampled_from([0.0, 0.1, 0.25, 0.4]))
    grid = random_grid(rows, cols, density, np.random.default_rng(draw(st.integers(0, 2**32 - 1))))
    free = [tuple(int(v) for v in rc) for rc in np.argwhere(~grid)]
    if len(free) < 2:
        grid[:] = False
        free = [(0, 0), (rows - 1, cols - 1)]
    i, j = draw(st.lists(st.integers(0, len(free) - 1), min_size=2, max_size=2, unique=True))
    return grid, free[i], free[j]


@PROPERTY
@given(case=planned(), seed=st.integers(0, 1000))
def test_smoothing_aco_paths_never_crosses_blocked_and_never_lengthens(case, seed):
    grid, start, goal = case
    r = plan_path(grid, start, goal, ants=5, iterations=5, seed=seed, heuristic="euclid")
    if r.ok:
        _assert_smoothing_properties(grid, r.cells)
        assert r.waypoints == smooth_path(grid, r.cells)
        assert r.smoothed_length == pytest.approx(path_length(r.waypoints))


@PROPERTY
@given(case=planned())
def test_smoothing_optimal_paths_never_crosses_blocked_and_never_lengthens(case):
    grid, start, goal = case
    cells, _ = astar(grid, start, goal)
    if cells:
        _assert_smoothing_properties(grid, cells)
