"""Rays on the grid: the cells a beam from any point passes (`ray_cells`), and what a sonar ping tells.

A beam from an arbitrary point stops at the first cell it enters, and through a
grid corner it enters the diagonal cell (Amanatides & Woo's voxel traversal;
between cell centres `companion.grid.segment_cells` is the exact supercover).
The traversal and the ping's cells (`scan_cells`) are compiled: each fish's
sonar casts 24 beams five times a second, and with 64 fish in one companion the
interpreted loops were a tenth of its interpreter's time. They keep the
interpreter lock (no ``nogil``): a call takes microseconds, and a thread that let
go of the lock would queue again for it behind the other fish's threads.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


def ray_cells(row: float, col: float, bearing_rad: float, length_cells: float):
    """The cells a ray passes from fractional ``(row, col)`` along a bearing, in order, with entry distances.

    An iterator of ``((r, c), t_enter)``, starting with the origin cell at 0.0, up
    to ``length_cells``. Bearing 0 = north (towards row 0), pi/2 = east. Where the
    ray crosses a grid corner exactly, the diagonal cell follows (the two side
    cells are not given). Amanatides & Woo's voxel traversal (`ray_walk`).

    >>> [c for c, _ in ray_cells(0.5, 0.5, math.pi / 2, 2.0)]
    [(0, 0), (0, 1), (0, 2)]
    """
    check_length(length_cells)
    cap = ray_capacity(length_cells)
    rc, ts = np.empty((2, cap), np.int64), np.empty(cap)
    n = ray_walk(row, col, bearing_rad, length_cells, rc[0], rc[1], ts)
    rows, cols = rc[:, :n].tolist()
    return zip(zip(rows, cols), ts[:n].tolist())


def check_length(length_cells: float) -> None:
    """Raise ``ValueError`` for a ray length the kernels cannot walk (they take it as finite)."""
    if not math.isfinite(length_cells):
        raise ValueError(f"ray length {length_cells!r} is not finite")


@njit(cache=True)
def ray_capacity(length_cells):
    """How many cells a ray of ``length_cells`` (finite) can pass at most: one per grid line it crosses (at
    most sqrt(2) per cell of length, and one more on each axis), and its own."""
    return 2 * max(math.ceil(length_cells), 0) + 3


@njit(cache=True)
def ray_walk(row, col, bearing_rad, length_cells, out_r, out_c, out_t):
    """`ray_cells` into ``out_r``, ``out_c``, ``out_t`` (`ray_capacity` long at least); returns how many."""
    r, c = math.floor(row), math.floor(col)
    step_r, t_r, dt_r = _ray_axis(row, -math.cos(bearing_rad))
    step_c, t_c, dt_c = _ray_axis(col, math.sin(bearing_rad))
    out_r[0], out_c[0], out_t[0] = r, c, 0.0
    n = 1
    while n < len(out_r):
        t = min(t_r, t_c)
        if t > length_cells:
            break
        if abs(t_r - t_c) <= 1e-12:
            r, c, t_r, t_c = r + step_r, c + step_c, t_r + dt_r, t_c + dt_c
        elif t_r < t_c:
            r, t_r = r + step_r, t_r + dt_r
        else:
            c, t_c = c + step_c, t_c + dt_c
        out_r[n], out_c[n], out_t[n] = r, c, t
        n += 1
    return n


@njit(cache=True)
def _ray_axis(x, d):
    """Step, distance to the first boundary and distance between boundaries along one axis."""
    if abs(d) < 1e-15:
        return 0, math.inf, math.inf
    if d > 0:
        return 1, (math.floor(x) + 1 - x) / d, 1 / d
    return -1, (x - math.floor(x)) / -d, 1 / -d


@njit(cache=True)
def scan_cells(row, col, bearings_rad, lengths, hits, chart, graze_cells, explain_radius_cells):
    """The cells on the grid one ping tells about, in the order first told, and whether each is a return.

    A beam of ``lengths[i]`` cells (a return at its end where ``hits[i]``) adds a miss to each cell
    it crosses at least ``graze_cells`` of, short of the return (not the fish's own cell); a return from a
    cell outweighs a miss from another beam of the same ping. The cell a return came from: the beam
    stops on the boundary of the blocked cell (ranges are whole centimetres, and the pose is up to
    one position message old), and a beam through a corner stops at a side cell it only touches. So
    a charted cell within ``explain_radius_cells`` of the hit point explains the echo (no new
    evidence); otherwise the echo belongs to the cell the beam was entering (`companion.world`).
    """
    rows, cols = chart.shape
    own_r, own_c = math.floor(row), math.floor(col)
    told = np.zeros((rows, cols), np.int8)  # 0: nothing, 1: a miss, 2: a return
    cap = 3
    for length in lengths:
        cap = max(cap, ray_capacity(length + 1e-6))
    rr, rc, rt = np.empty(cap, np.int64), np.empty(cap, np.int64), np.empty(cap)
    out_r, out_c = np.empty(cap * len(lengths) + 1, np.int64), np.empty(cap * len(lengths) + 1, np.int64)
    n = 0
    for k in range(len(lengths)):
        length, hit, b = lengths[k], hits[k], bearings_rad[k]
        m = ray_walk(row, col, b, length + 1e-6, rr, rc, rt)
        if hit:
            j = 0
            while j < m and rt[j] < length - 1e-6:
                j += 1
            m = j
        for i in range(m):
            r, c = rr[i], rc[i]
            t_out = rt[i + 1] if i + 1 < m else length
            if (r == own_r and c == own_c) or t_out - rt[i] < graze_cells:
                continue
            if 0 <= r < rows and 0 <= c < cols and told[r, c] != 2:
                if told[r, c] == 0:
                    out_r[n], out_c[n] = r, c
                    n += 1
                told[r, c] = 1
        if not hit:
            continue
        pr, pc = row - length * math.cos(b), col + length * math.sin(b)
        rad = explain_radius_cells
        explained = False
        for r in range(math.floor(pr - rad), math.floor(pr + rad) + 1):
            for c in range(math.floor(pc - rad), math.floor(pc + rad) + 1):
                if 0 <= r < rows and 0 <= c < cols and chart[r, c]:
                    dr = max(r - pr, 0.0, pr - (r + 1))
                    dc = max(c - pc, 0.0, pc - (c + 1))
                    if math.hypot(dr, dc) <= rad:
                        explained = True
        if explained:
            continue
        d = length + 0.02
        r, c = math.floor(row - d * math.cos(b)), math.floor(col + d * math.sin(b))
        if (r != own_r or c != own_c) and 0 <= r < rows and 0 <= c < cols:
            if told[r, c] == 0:
                out_r[n], out_c[n] = r, c
                n += 1
            told[r, c] = 2
    hit_out = np.empty(n, np.bool_)
    for i in range(n):
        hit_out[i] = told[out_r[i], out_c[i]] == 2
    return out_r[:n], out_c[:n], hit_out


def warm_up() -> None:
    """Compile the kernels, or load them from numba's cache, now: at a fish's first ping that took 0.3 s
    with the cache (seconds without), with the fleet under way."""
    list(ray_cells(0.5, 0.5, 0.0, 1.0))
    scan_cells(0.5, 0.5, np.zeros(1), np.ones(1), np.ones(1, np.bool_), np.zeros((1, 1), np.bool_), 0.3, 0.3)
