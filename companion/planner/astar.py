"""Exact shortest paths on the same move model as the ant colony: A* and a cost-to-go field.

The yardstick for the ACO (tests and `shoal bench`), the ``--algorithm astar``
planner, and the source of the ACO's default heuristic (the obstacle-aware
distance from every cell to the goal).

Move model (shared with `companion.planner.aco`): 8-connected steps of cost 1
(orthogonal) or sqrt(2) (diagonal), no diagonal step past a blocked orthogonal
neighbour; 4-connected as an option.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from companion.grid import as_grid, check_cell, moves

INF = math.inf


@njit(cache=True, nogil=True)
def _heap_push(heap_key, heap_val, size, key, val):
    i = size
    heap_key[i] = key
    heap_val[i] = val
    while i > 0:
        parent = (i - 1) >> 1
        if heap_key[parent] <= heap_key[i]:
            break
        heap_key[parent], heap_key[i] = heap_key[i], heap_key[parent]
        heap_val[parent], heap_val[i] = heap_val[i], heap_val[parent]
        i = parent
    return size + 1


@njit(cache=True, nogil=True)
def _heap_pop(heap_key, heap_val, size):
    key = heap_key[0]
    val = heap_val[0]
    size -= 1
    heap_key[0] = heap_key[size]
    heap_val[0] = heap_val[size]
    i = 0
    while True:
        left = 2 * i + 1
        if left >= size:
            break
        child = left
        if left + 1 < size and heap_key[left + 1] < heap_key[left]:
            child = left + 1
        if heap_key[i] <= heap_key[child]:
            break
        heap_key[child], heap_key[i] = heap_key[i], heap_key[child]
        heap_val[child], heap_val[i] = heap_val[i], heap_val[child]
        i = child
    return key, val, size


@njit(cache=True, nogil=True)
def step_ok(blocked, rows, cols, r, c, dr, dc):
    """Whether the step (r, c) -> (r + dr, c + dc) is legal: on the grid, free, no corner cut."""
    nr = r + dr
    nc = c + dc
    if nr < 0 or nr >= rows or nc < 0 or nc >= cols or blocked[nr, nc]:
        return False
    if dr != 0 and dc != 0:
        if blocked[r + dr, c] or blocked[r, c + dc]:
            return False
    return True


@njit(cache=True, nogil=True)
def _search(blocked, move_arr, source, target, use_octile):
    """Dijkstra from ``source`` (A* towards ``target`` when ``use_octile``); target -1 = whole grid.

    Returns (dist, parent) over flat cell indices; unreachable cells keep dist = inf.
    Diagonal moves imply the octile heuristic h = max(dr, dc) + (sqrt2 - 1) min(dr, dc),
    which is consistent for this move model, so the first pop of the target is optimal.
    """
    rows, cols = blocked.shape
    n = rows * cols
    dist = np.full(n, np.inf)
    parent = np.full(n, -1, np.int64)
    closed = np.zeros(n, np.bool_)
    cap = n * move_arr.shape[0] + 1
    heap_key = np.empty(cap)
    heap_val = np.empty(cap, np.int64)
    size = 0
    tr = target // cols
    tc = target % cols
    dist[source] = 0.0
    size = _heap_push(heap_key, heap_val, size, 0.0, source)
    diag = math.sqrt(2.0) - 1.0
    while size > 0:
        _, cur, size = _heap_pop(heap_key, heap_val, size)
        if closed[cur]:
            continue
        closed[cur] = True
        if cur == target:
            break
        r = cur // cols
        c = cur % cols
        for k in range(move_arr.shape[0]):
            dr = move_arr[k, 0]
            dc = move_arr[k, 1]
            if not step_ok(blocked, rows, cols, r, c, dr, dc):
                continue
            nxt = (r + dr) * cols + (c + dc)
            nd = dist[cur] + (1.4142135623730951 if dr != 0 and dc != 0 else 1.0)
            if nd < dist[nxt] - 1e-12:
                dist[nxt] = nd
                parent[nxt] = cur
                h = 0.0
                if use_octile:
                    ar = abs(r + dr - tr)
                    ac = abs(c + dc - tc)
                    h = max(ar, ac) + diag * min(ar, ac)
                size = _heap_push(heap_key, heap_val, size, nd + h, nxt)
    return dist, parent


def cost_to_go(grid, goal, connectivity: int = 8) -> np.ndarray:
    """Shortest path length from every cell to ``goal`` (inf where the goal is unreachable).

    The move model is symmetric, so one Dijkstra from the goal gives the
    distance *to* the goal from every cell.

    >>> g = np.zeros((3, 3), bool); g[1, 1] = True
    >>> float(cost_to_go(g, (0, 0))[2, 2])
    4.0
    """
    blocked = as_grid(grid)
    goal = check_cell(blocked, goal, "goal")
    rows, cols = blocked.shape
    mv = moves(connectivity)
    dist, _ = _search(blocked, mv, goal[0] * cols + goal[1], -1, False)
    return dist.reshape(rows, cols)


def astar(grid, start, goal, connectivity: int = 8) -> tuple[list[tuple[int, int]], float]:
    """An optimal path and its length; ``([], inf)`` when the goal is unreachable.

    Parameters
    ----------
    grid : 2-D bool array, True = blocked
    start, goal : (row, col)
    connectivity : 8 (default) or 4

    Raises
    ------
    ValueError
        If start or goal is off the grid or blocked.

    Examples
    --------
    >>> g = np.zeros((3, 4), bool); g[0:2, 1] = True
    >>> cells, length = astar(g, (0, 0), (0, 2))
    >>> cells, round(length, 4)
    ([(0, 0), (1, 0), (2, 0), (2, 1), (2, 2), (1, 2), (0, 2)], 6.0)

    (no diagonal past the blocked (1, 1), so the way round is 6 orthogonal steps.)
    """
    blocked = as_grid(grid)
    start = check_cell(blocked, start, "start")
    goal = check_cell(blocked, goal, "goal")
    rows, cols = blocked.shape
    s = start[0] * cols + start[1]
    t = goal[0] * cols + goal[1]
    dist, parent = _search(blocked, moves(connectivity), s, t, connectivity == 8)
    if not np.isfinite(dist[t]):
        return [], INF
    cells = [t]
    while cells[-1] != s:
        cells.append(int(parent[cells[-1]]))
    return [divmod(int(v), cols) for v in reversed(cells)], float(dist[t])
