"""No-go and operating areas (polygons and circles in lat/lon) and the grid cells they block.

An operator draws areas where a fish must not go (exclusion) or must stay
(inclusion): a vehicle's geofence (`companion.fence`), a GeoJSON or a
QGroundControl ``.plan`` file (`companion.charts`). `rasterise` turns them
into the blocked cells of a `companion.grid.GridSpec`:

* a cell is blocked by an exclusion area that covers any part of it with
  positive area: the fish must not clip a corner of a no-go area, but a
  polygon drawn along a cell's edge (touching it on a line or a point only)
  leaves the cell free, so an area drawn on the grid lines blocks exactly
  the cells inside them;
* with inclusion areas, a cell is blocked unless it lies wholly inside every
  one of them (ArduPilot breaches the fence outside any inclusion area, so
  the water a fish may use is their intersection);
* both rules look at the cell less a margin of `EDGE_TOLERANCE_M` (1 cm) along
  its edges: a MAVLink fence carries positions to 1e-7 degree (about 1 cm), so
  a vertex an operator put on a grid line comes back up to half a centimetre
  off it, and that must not block the cells next to the line.

Geometry is done by shapely on the local tangent plane of the grid
(`GridSpec.latlon_to_ne`, the one lat/lon <-> metres conversion), in cell
units: x = column, y = row. Polygons are intersected with each cell's square
(less the margin); circles (radius in metres) are compared with the distance
from their centre to that square (covers part of it: its nearest point is
nearer than the radius) and to its farthest corner (holds all of it).

Examples
--------
>>> spec = GridSpec(rows=3, cols=3, cell_m=1.0, origin_lat=0.0, origin_lon=0.0)
>>> rows_cols = [(0.5, 0.5), (0.5, 2.0), (2.0, 2.0), (2.0, 0.5)]  # (row, col) corners of a square
>>> square = Area.polygon([spec.ne_to_latlon(-r, c) for r, c in rows_cols], inclusion=False)
>>> rasterise([square], spec).astype(int).tolist()
[[1, 1, 0], [1, 1, 0], [0, 0, 0]]
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
import shapely

from companion.grid import GridSpec

EDGE_TOLERANCE_M = 0.01
"""An area must reach this far past a cell's edge to count in the cell (the resolution of MAVLink positions)."""
AREA_EPS = 1e-12
"""Overlaps smaller than this (cells squared) are rounding, not area."""

LatLon = tuple[float, float]


class AreaError(ValueError):
    """An area that cannot be drawn: too few vertices, a coordinate off the globe, a bad radius."""


def check_latlon(lat: float, lon: float) -> LatLon:
    """``(lat, lon)`` as floats if both are finite and on the globe; else `AreaError`.

    >>> check_latlon(33.8, -118.4)
    (33.8, -118.4)
    >>> check_latlon(91.0, 0.0)
    Traceback (most recent call last):
    ...
    companion.areas.AreaError: latitude 91.0 is not in [-90, 90]
    """
    try:
        lat, lon = float(lat), float(lon)
    except (TypeError, ValueError):
        raise AreaError(f"coordinates {lat!r}, {lon!r} are not numbers") from None
    if not math.isfinite(lat) or not -90.0 <= lat <= 90.0:
        raise AreaError(f"latitude {lat!r} is not in [-90, 90]")
    if not math.isfinite(lon) or not -180.0 <= lon <= 180.0:
        raise AreaError(f"longitude {lon!r} is not in [-180, 180]")
    return lat, lon


@dataclass(frozen=True)
class Area:
    """A polygon (``vertices``, optional ``holes``) or a circle (``centre``, ``radius_m``), lat/lon degrees.

    Build them with `polygon` and `circle`, which validate.
    """

    inclusion: bool
    vertices: tuple[LatLon, ...] = ()
    holes: tuple[tuple[LatLon, ...], ...] = ()
    centre: LatLon | None = None
    radius_m: float = 0.0

    @property
    def is_circle(self) -> bool:
        return self.centre is not None

    @classmethod
    def polygon(cls, vertices: Iterable[Sequence[float]], inclusion: bool,
                holes: Iterable[Iterable[Sequence[float]]] = ()) -> Area:
        """A polygon of at least 3 distinct ``(lat, lon)`` vertices (a repeated first vertex is dropped).

        Raises
        ------
        AreaError
            Fewer than 3 vertices, a coordinate off the globe, or edges that cross.
        """
        ring = _ring(vertices)
        area = cls(bool(inclusion), ring, tuple(_ring(h) for h in holes))
        shape = shapely.Polygon(area.vertices, area.holes)  # validity does not depend on the projection
        if not shape.is_valid:
            raise AreaError(f"polygon is not simple ({shapely.is_valid_reason(shape)})")
        return area

    @classmethod
    def circle(cls, centre: Sequence[float], radius_m: float, inclusion: bool) -> Area:
        """A circle round ``(lat, lon)``; the radius must be a positive finite number of metres."""
        if len(centre) != 2:
            raise AreaError(f"circle centre {list(centre)!r} is not [lat, lon]")
        try:
            radius = float(radius_m)
        except (TypeError, ValueError):
            raise AreaError(f"circle radius {radius_m!r} is not a number") from None
        if not math.isfinite(radius) or radius <= 0.0:
            raise AreaError(f"circle radius {radius!r} m is not a positive number")
        return cls(bool(inclusion), centre=check_latlon(*centre), radius_m=radius)

    def describe(self) -> str:
        """One phrase for logs: ``"exclusion polygon of 4 vertices"``, ``"inclusion circle of 5.0 m"``."""
        kind = "inclusion" if self.inclusion else "exclusion"
        if self.is_circle:
            return f"{kind} circle of {self.radius_m:g} m"
        return f"{kind} polygon of {len(self.vertices)} vertices"


def _ring(vertices: Iterable[Sequence[float]]) -> tuple[LatLon, ...]:
    points = []
    for v in vertices:
        if len(v) != 2:
            raise AreaError(f"vertex {list(v)!r} is not [lat, lon]")
        points.append(check_latlon(*v))
    if len(points) > 1 and points[0] == points[-1]:
        points.pop()  # closed rings (GeoJSON) repeat the first vertex
    if len(set(points)) < 3:
        raise AreaError(f"polygon has {len(set(points))} distinct vertices; at least 3 are needed")
    return tuple(points)


def rasterise(areas: Iterable[Area], spec: GridSpec) -> np.ndarray:
    """The cells of ``spec`` the areas block (True = blocked); see the module docstring for the rule."""
    rows, cols = spec.shape
    rr, cc = np.mgrid[0:rows, 0:cols]
    r0, c0 = rr.ravel().astype(float), cc.ravel().astype(float)
    t = min(EDGE_TOLERANCE_M / spec.cell_m, 0.25)
    cells = shapely.box(c0 + t, r0 + t, c0 + 1.0 - t, r0 + 1.0 - t)  # x = column, y = row
    blocked = np.zeros(rows * cols, bool)
    for area in areas:
        if area.inclusion:
            blocked |= ~_holds(area, cells, spec)
        else:
            blocked |= _covers(area, cells, spec)
    return blocked.reshape(rows, cols)


def _grid_xy(spec: GridSpec, lat: float, lon: float) -> tuple[float, float]:
    """(x = column, y = row), fractional, of a position."""
    row, col = spec.ne_to_rc(*spec.latlon_to_ne(lat, lon))
    return col, row


def _shape(area: Area, spec: GridSpec):
    if area.is_circle:
        return shapely.Point(_grid_xy(spec, *area.centre))
    return shapely.Polygon([_grid_xy(spec, *v) for v in area.vertices],
                           [[_grid_xy(spec, *v) for v in h] for h in area.holes])


def _covers(area: Area, cells, spec: GridSpec) -> np.ndarray:
    """Whether the area overlaps each cell with positive area."""
    shape = _shape(area, spec)
    if area.is_circle:
        return shapely.distance(cells, shape) < area.radius_m / spec.cell_m
    near = shapely.intersects(cells, shape)
    out = np.zeros(len(cells), bool)
    out[near] = shapely.area(shapely.intersection(cells[near], shape)) > AREA_EPS
    return out


def _holds(area: Area, cells, spec: GridSpec) -> np.ndarray:
    """Whether each cell lies wholly inside the area."""
    shape = _shape(area, spec)
    if area.is_circle:
        # the discrete Hausdorff distance from a square's corners to a point is its farthest corner
        return shapely.hausdorff_distance(cells, shape) <= area.radius_m / spec.cell_m
    return shapely.area(shapely.difference(cells, shape)) <= AREA_EPS
