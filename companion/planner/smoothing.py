"""Line-of-sight shortcutting of a grid path into waypoints.

A shortcut from cell a to cell b is taken only when the straight segment
between their centres touches free cells only: its supercover
(`companion.grid.segment_cells`), where a pass exactly through a grid corner
touches all the cells round that corner, so a shortcut never squeezes between
two blocked cells that meet at a corner (the planner's no-corner-cutting rule).

Shortcutting never lengthens the path: each straight segment is at most as
long as the stretch of grid path it replaces (triangle inequality).
"""

from __future__ import annotations

import numpy as np

from companion.grid import Cell, segment_cells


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
