"""Occupancy grid, move model and geometry: cell <-> local metres <-> lat/lon.

This is the one place where shoal converts between the three ways of naming a
position:

* a grid cell ``(row, col)``, 0-based, row 0 at the north edge, col 0 at the
  west edge;
* local metres ``(north, east)`` from the north-west corner of the grid, so a
  cell centre is ``north = -(row + 0.5) * cell_m``, ``east = (col + 0.5) * cell_m``;
* WGS-84 latitude/longitude from an equirectangular local tangent plane around
  that corner (accurate to centimetres inside a few kilometres).

It also holds the paper's grid numbering (cells numbered left to right, top to
bottom), the map file loaders (MovingAI ``.map`` and ``.npy``) and the raster
geometry every other module uses: the exact supercover of a segment between
cell centres (`segment_cells`, the planner's line of sight), the ray traversal
from any point (`companion.rays.ray_cells`, sonar beams) and the band round a segment built
on it (`band_cells`, published tracks and clear-line checks).

Two traversals because they answer two questions: between cell centres the
integer supercover is exact and, where a segment passes a grid corner, counts
both side cells (a path must not squeeze between two rocks that meet at a
corner); a beam from an arbitrary point stops at the first cell it enters, and
through a corner it enters the diagonal cell.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from companion.rays import ray_cells

EARTH_RADIUS_M = 6_378_137.0  # WGS-84 equatorial radius

SQRT2 = math.sqrt(2.0)

# Neighbour offsets (d_row, d_col). The 8-connected list starts with the four
# orthogonal moves so that a 4-connected grid is its prefix.
MOVES_8 = np.array(
    [(-1, 0), (0, 1), (1, 0), (0, -1), (-1, 1), (1, 1), (1, -1), (-1, -1)], dtype=np.int64
)
MOVES_4 = MOVES_8[:4]

MOVINGAI_FREE = frozenset(".GS")
MOVINGAI_BLOCKED = frozenset("@OTW")


class MapFormatError(ValueError):
    """A map file that cannot be read as an occupancy grid."""


Cell = tuple[int, int]
Point = tuple[float, float]  # fractional (row, col): cell (r, c) spans [r, r + 1) x [c, c + 1)


# --------------------------------------------------------------------------
# The paper's grid numbering
# --------------------------------------------------------------------------


def cell_number(cell: Cell, cols: int) -> int:
    """Grid number R of a cell, counting left to right, top to bottom from 0.

    >>> cell_number((1, 2), cols=30)
    32
    """
    return cell[0] * cols + cell[1]


def number_to_xy(number: int, cols: int) -> tuple[int, int]:
    """The paper's 1-based coordinates of grid number R: ``x = R % N + 1``, ``y = R // N + 1``.

    >>> number_to_xy(32, cols=30)
    (3, 2)
    """
    return number % cols + 1, number // cols + 1


def xy_to_cell(x: int, y: int) -> Cell:
    """Inverse of the paper's numbering: 1-based ``(x, y)`` to ``(row, col)``.

    >>> xy_to_cell(3, 2)
    (1, 2)
    """
    return y - 1, x - 1


# --------------------------------------------------------------------------
# Move model
# --------------------------------------------------------------------------


def moves(connectivity: int) -> np.ndarray:
    """The neighbour offsets for a 4- or 8-connected grid."""
    if connectivity == 8:
        return MOVES_8
    if connectivity == 4:
        return MOVES_4
    raise ValueError(f"connectivity must be 4 or 8, not {connectivity!r}")


def step_allowed(grid: np.ndarray, cell: Cell, nxt: Cell) -> bool:
    """Whether one step from ``cell`` to the adjacent ``nxt`` is legal.

    Legal: ``nxt`` on the grid and free, and for a diagonal step both
    orthogonal neighbours it passes are free too (no corner cutting).

    >>> g = np.zeros((2, 2), bool); g[0, 1] = True
    >>> step_allowed(g, (0, 0), (1, 1)), step_allowed(g, (0, 0), (1, 0))
    (False, True)
    """
    rows, cols = grid.shape
    r, c = nxt
    if not (0 <= r < rows and 0 <= c < cols) or grid[r, c]:
        return False
    dr, dc = r - cell[0], c - cell[1]
    if max(abs(dr), abs(dc)) != 1:
        return False
    if dr and dc:
        return not grid[cell[0] + dr, cell[1]] and not grid[cell[0], cell[1] + dc]
    return True


def path_length(cells) -> float:
    """Sum of the step lengths of a cell path (1 orthogonal, sqrt(2) diagonal, 0 wait).

    >>> round(path_length([(0, 0), (0, 1), (1, 2)]), 4)
    2.4142
    """
    pts = np.asarray(cells, dtype=float).reshape(-1, 2)
    if len(pts) < 2:
        return 0.0
    return float(np.hypot(*np.diff(pts, axis=0).T).sum())


def check_cell(grid: np.ndarray, cell, name: str) -> Cell:
    """Validate that ``cell`` is a free cell of ``grid``; return it as a tuple of ints.

    Raises
    ------
    ValueError
        If the cell is malformed, off the grid or blocked; the message names it.
    """
    try:
        r, c = (int(v) for v in cell)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a (row, col) pair, not {cell!r}") from None
    rows, cols = grid.shape
    if not (0 <= r < rows and 0 <= c < cols):
        raise ValueError(f"{name} {(r, c)} is off the {rows} x {cols} grid")
    if grid[r, c]:
        raise ValueError(f"{name} {(r, c)} is a blocked cell")
    return r, c


def as_grid(grid) -> np.ndarray:
    """Check that ``grid`` is a non-empty 2-D occupancy array; return it as a C-contiguous bool array."""
    arr = np.asarray(grid)
    if arr.ndim != 2 or arr.shape[0] < 1 or arr.shape[1] < 1:
        raise ValueError(f"grid must be a non-empty 2-D array, not shape {arr.shape}")
    return np.ascontiguousarray(arr, dtype=bool)


# --------------------------------------------------------------------------
# Geometry
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class GridSpec:
    """Where the grid lies in the world: its size, cell size and north-west corner.

    >>> g = GridSpec(rows=30, cols=30, cell_m=1.0, origin_lat=33.8103, origin_lon=-118.3939)
    >>> g.cell_center_ne((0, 0))
    (-0.5, 0.5)
    >>> g.ne_to_cell(*g.cell_center_ne((12, 7)))
    (12, 7)
    >>> g.latlon_to_cell(*g.cell_latlon((29, 3)))
    (29, 3)
    """

    rows: int
    cols: int
    cell_m: float
    origin_lat: float
    origin_lon: float
    depth_m: float = 2.0

    @property
    def shape(self) -> tuple[int, int]:
        return self.rows, self.cols

    def contains(self, cell: Cell) -> bool:
        return 0 <= cell[0] < self.rows and 0 <= cell[1] < self.cols

    def cell_center_ne(self, cell: Cell) -> tuple[float, float]:
        """Local (north_m, east_m) of a cell centre from the north-west corner."""
        return -(cell[0] + 0.5) * self.cell_m, (cell[1] + 0.5) * self.cell_m

    def ne_to_rc(self, north_m: float, east_m: float) -> tuple[float, float]:
        """Fractional (row, col) coordinates of a local point; cell centres are at .5."""
        return -north_m / self.cell_m, east_m / self.cell_m

    def ne_to_cell(self, north_m: float, east_m: float) -> Cell:
        """The cell that contains a local point (it may lie off the grid; see `contains`)."""
        r, c = self.ne_to_rc(north_m, east_m)
        return math.floor(r), math.floor(c)

    def ne_to_latlon(self, north_m: float, east_m: float) -> tuple[float, float]:
        """Equirectangular projection around the north-west corner."""
        lat = self.origin_lat + math.degrees(north_m / EARTH_RADIUS_M)
        lon = self.origin_lon + math.degrees(
            east_m / (EARTH_RADIUS_M * math.cos(math.radians(self.origin_lat)))
        )
        return lat, lon

    def latlon_to_ne(self, lat: float, lon: float) -> tuple[float, float]:
        north = math.radians(lat - self.origin_lat) * EARTH_RADIUS_M
        east = (
            math.radians(lon - self.origin_lon)
            * EARTH_RADIUS_M
            * math.cos(math.radians(self.origin_lat))
        )
        return north, east

    def cell_latlon(self, cell: Cell) -> tuple[float, float]:
        return self.ne_to_latlon(*self.cell_center_ne(cell))

    def latlon_to_cell(self, lat: float, lon: float) -> Cell:
        return self.ne_to_cell(*self.latlon_to_ne(lat, lon))

    def agrees_with(self, other: GridSpec, tol_m: float = 0.01) -> list[str]:
        """Names of the fields on which two specs disagree (empty when they agree)."""
        bad = [f for f in ("rows", "cols") if getattr(self, f) != getattr(other, f)]
        if abs(self.cell_m - other.cell_m) > 1e-9:
            bad.append("cell_m")
        n, e = self.latlon_to_ne(other.origin_lat, other.origin_lon)
        if math.hypot(n, e) > tol_m:
            bad.append("origin")
        return bad


# --------------------------------------------------------------------------
# Map files
# --------------------------------------------------------------------------


def load_map(path) -> np.ndarray:
    """Load an occupancy grid (True = blocked) from a MovingAI ``.map`` or a ``.npy`` file.

    Raises
    ------
    MapFormatError
        If the file is missing or malformed; the message names the file and the problem.
    """
    path = Path(path)
    if not path.is_file():
        raise MapFormatError(f"{path}: no such map file")
    if path.suffix == ".npy":
        return _load_npy(path)
    return parse_movingai(path.read_text(encoding="utf-8", errors="replace"), str(path))


def _load_npy(path: Path) -> np.ndarray:
    try:
        arr = np.load(path, allow_pickle=False)
    except (ValueError, OSError) as exc:
        raise MapFormatError(f"{path}: not a readable .npy array ({exc})") from None
    if arr.ndim != 2 or 0 in arr.shape:
        raise MapFormatError(f"{path}: expected a 2-D array, got shape {arr.shape}")
    if arr.dtype != bool and not np.isin(arr, (0, 1)).all():
        raise MapFormatError(f"{path}: values must be boolean or 0/1 (dtype {arr.dtype})")
    return np.ascontiguousarray(arr, dtype=bool)


def parse_movingai(text: str, source: str = "<map>") -> np.ndarray:
    """Parse the MovingAI grid format (``type``, ``height``, ``width``, ``map``, rows).

    >>> parse_movingai("type octile\\nheight 2\\nwidth 3\\nmap\\n.@.\\n..T\\n").astype(int).tolist()
    [[0, 1, 0], [0, 0, 1]]
    """
    lines = text.splitlines()
    header: dict[str, str] = {}
    i = 0
    while i < len(lines):
        words = lines[i].split()
        i += 1
        if not words:
            continue
        if words[0].lower() == "map":
            break
        if len(words) != 2:
            raise MapFormatError(f"{source}:{i}: bad header line {lines[i - 1]!r}")
        header[words[0].lower()] = words[1]
    else:
        raise MapFormatError(f"{source}: no 'map' line")
    height = _header_int(header, "height", source)
    width = _header_int(header, "width", source)
    rows = [ln.rstrip("\r\n") for ln in lines[i : i + height]]
    if len(rows) != height:
        raise MapFormatError(f"{source}: header says height {height}, found {len(rows)} rows")
    grid = np.zeros((height, width), dtype=bool)
    for r, row in enumerate(rows):
        if len(row) != width:
            raise MapFormatError(
                f"{source}:{i + r + 1}: row {r} has {len(row)} cells, header says width {width}"
            )
        for c, ch in enumerate(row):
            if ch in MOVINGAI_BLOCKED:
                grid[r, c] = True
            elif ch not in MOVINGAI_FREE:
                raise MapFormatError(f"{source}:{i + r + 1}: unknown terrain {ch!r} at column {c}")
    return grid


def _header_int(header: dict[str, str], key: str, source: str) -> int:
    if key not in header:
        raise MapFormatError(f"{source}: header has no '{key}'")
    try:
        value = int(header[key])
    except ValueError:
        raise MapFormatError(f"{source}: {key} {header[key]!r} is not an integer") from None
    if value < 1:
        raise MapFormatError(f"{source}: {key} must be positive, not {value}")
    return value


def format_movingai(grid: np.ndarray) -> str:
    """The MovingAI text of a grid (inverse of `parse_movingai`)."""
    rows = ["".join("@" if b else "." for b in row) for row in np.asarray(grid, bool)]
    return f"type octile\nheight {grid.shape[0]}\nwidth {grid.shape[1]}\nmap\n" + "\n".join(rows) + "\n"


def random_grid(rows: int, cols: int, density: float, rng: np.random.Generator) -> np.ndarray:
    """A random obstacle grid, each cell blocked with probability ``density``."""
    return rng.random((rows, cols)) < density


# --------------------------------------------------------------------------
# Raster geometry: supercover, bands, points near cells
# --------------------------------------------------------------------------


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


def centre(cell: Cell) -> Point:
    """The centre of a cell as a fractional (row, col).

    >>> centre((2, 3))
    (2.5, 3.5)
    """
    return (cell[0] + 0.5, cell[1] + 0.5)


def cell_of(p: Point) -> Cell:
    """The cell that holds a fractional (row, col) point.

    >>> cell_of((2.9, -0.1))
    (2, -1)
    """
    return (math.floor(p[0]), math.floor(p[1]))


def band_cells(a: Point, b: Point, halfwidth: float) -> set[Cell]:
    """Cells touched by a band of ``halfwidth`` (< 0.5) cells either side of the segment from a to b.

    The segment and its two edges traced with `ray_cells`; with a half-width
    under half a cell no cell can lie between the three lines unseen.

    >>> sorted(band_cells((0.5, 0.5), (0.5, 2.5), 0.25))
    [(0, 0), (0, 1), (0, 2)]
    >>> sorted(band_cells((0.5, 0.9), (2.5, 0.9), 0.25))
    [(0, 0), (0, 1), (1, 0), (1, 1), (2, 0), (2, 1)]
    """
    length = math.dist(a, b)
    if length < 1e-9:
        return {cell_of(a)}
    bearing = math.atan2(b[1] - a[1], -(b[0] - a[0]))
    pr, pc = (b[1] - a[1]) / length * halfwidth, (b[0] - a[0]) / length * halfwidth  # perpendicular offset
    out = set()
    for side in (-1.0, 0.0, 1.0):
        out.update(c for c, _ in ray_cells(a[0] + side * pr, a[1] - side * pc, bearing, length))
    return out


def cells_near(p: Point, radius: float) -> set[Cell]:
    """Cells closer than ``radius`` (< 1) to point p: its own, and up to three round a corner it is near.

    >>> sorted(cells_near((0.5, 0.5), 0.35)), sorted(cells_near((0.9, 0.2), 0.35))
    ([(0, 0)], [(0, -1), (0, 0), (1, -1), (1, 0)])
    """
    r, c = cell_of(p)
    out = set()
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            # distance from p to the square of cell (r + dr, c + dc), per axis
            gr = max(r + dr - p[0], 0.0, p[0] - (r + dr + 1))
            gc = max(c + dc - p[1], 0.0, p[1] - (c + dc + 1))
            if math.hypot(gr, gc) < radius:
                out.add((r + dr, c + dc))
    return out


def clear_line(grid: np.ndarray, p: Point, cell: Cell, halfwidth: float = 0.25) -> bool:
    """Whether a band of ``halfwidth`` cells round the segment from point p to a cell centre is free.

    The cell that holds p does not count: a fish is there, whatever the map
    says (as the planner frees its start cell), and the way out is all that
    matters. From inside ``cell`` itself the way is clear: the fish swims
    to its centre within the cell.

    >>> g = np.zeros((3, 3), bool); g[1, 1] = True
    >>> clear_line(g, (0.5, 0.5), (0, 2)), clear_line(g, (0.5, 0.5), (2, 2)), clear_line(g, (1.5, 1.5), (1, 2))
    (True, False, True)
    >>> clear_line(g, (0.9, 1.8), (0, 1))  # its band would touch the blocked [1, 1]
    True
    """
    rows, cols = grid.shape
    here = cell_of(p)
    if here == tuple(cell):
        return True
    return all(0 <= r < rows and 0 <= c < cols and not grid[r, c]
               for r, c in band_cells(p, centre(cell), halfwidth) if (r, c) != here)
