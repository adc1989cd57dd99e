"""Line-of-sight shortcutting of a grid path into waypoints.

A shortcut from cell a to cell b is taken only when the straight segment
between their centres touches free cells only. "Touches" is the supercover
of the segment: every cell whose interior the segment crosses, and where the
segment passes exactly through a grid corner, all the cells around that corner
(so a shortcut never squeezes between two blocked cells that meet at a corner,
the same rule as the planner's no-corner-cutting).

Shortcutting never lengthens the path: each straight segment is at most as
long as the stretch of grid path it replaces (triangle inequality).
"""

from __future__ import annotations

import numpy as np

from companion.grid import Cell


def segment_cells(a: Cell, b: Cell) -> list[Cell]:
    """The supercover of the segment between the centres of cells a and b, in order from a.

    Exact integer arithmetic (Amanatides-Woo with a common denominator), so
    corner passes are detected exactly.

    >>> segment_cells((0, 0), (2, 1))
    [(0, 0), (1, 0), (1, 1), (2, 1)]
    >>> segment_cells((0, 0), (1, 1))
    [(0, 0), (1, 0), (0, 1), (1, 1)]
    """
    r, c = a
    dr, dc = b[0] - a[0], b[1] - a[1]
    sr, sc = (dr > 0) - (dr < 0), (dc > 0) - (dc < 0)
    nr, nc = abs(dr), abs(dc)
    out = [(r, c)]
    i = j = 0  # row / column boundaries crossed so far
    while i < nr or j < nc:
        # next row boundary at t = (2i+1) / (2 nr), next column boundary at (2j+1) / (2 nc)
        lhs = (2 * i + 1) * nc  # compares t_row * 2 nr nc
        rhs = (2 * j + 1) * nr
        if j >= nc or (i < nr and lhs < rhs):
            r += sr
            i += 1
        elif i >= nr or rhs < lhs:
            c += sc
            j += 1
        else:  # exactly through a corner: both side cells are touched
            out.append((r + sr, c))
            out.append((r, c + sc))
            r += sr
            c += sc
            i += 1
            j += 1
        out.append((r, c))
    return out


def line_of_sight(grid: np.ndarray, a: Cell, b: Cell) -> bool:
    """Whether the segment between the centres of a and b touches free cells only."""
    rows, cols = grid.shape
    for r, c in segment_cells(a, b):
        if not (0 <= r < rows and 0 <= c < cols) or grid[r, c]:
            return False
    return True


def smooth_path(grid: np.ndarray, cells: list[Cell]) -> list[Cell]:
    """Greedy shortcutting: from each kept waypoint, walk on along the path while the cells stay in sight.

    Scanning forward (not back from the end) keeps the cost near linear in
    the path length; waypoints are kept where sight is first lost.

    Returns the kept cells, first and last included.

    >>> g = np.zeros((3, 3), bool); g[1, 1] = True
    >>> smooth_path(g, [(0, 0), (0, 1), (0, 2), (1, 2), (2, 2)])
    [(0, 0), (0, 2), (2, 2)]
    >>> smooth_path(np.zeros((3, 3), bool), [(0, 0), (0, 1), (1, 2), (2, 2)])
    [(0, 0), (2, 2)]
    """
    if len(cells) <= 2:
        return list(cells)
    out = [cells[0]]
    i = 0
    while i < len(cells) - 1:
        j = i + 1
        while j + 1 < len(cells) and line_of_sight(grid, cells[i], cells[j + 1]):
            j += 1
        out.append(cells[j])
        i = j
    return out
