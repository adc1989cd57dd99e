"""Chart files -> the blocked grid a fish plans on: MovingAI/.npy grids, GeoJSON and QGroundControl plans.

`load_chart` reads any of them for a `companion.grid.GridSpec`:

* ``.map`` and ``.npy``: the grid itself (`companion.grid.load_map`);
* ``.geojson`` / ``.json``: a FeatureCollection (or one Feature) of
  ``Polygon``, ``MultiPolygon`` and ``Point`` features, coordinates
  ``[lon, lat]`` in WGS 84 as RFC 7946 says; a ``Point`` needs a
  ``radius_m`` property (a circle); a property ``"inclusion": true`` marks an
  operating area instead of a no-go area; polygon holes are kept;
* ``.plan``: a QGroundControl plan, its ``geoFence`` ``polygons``
  (``{"polygon": [[lat, lon], ...], "inclusion": bool}``) and ``circles``
  (``{"circle": {"center": [lat, lon], "radius": m}, "inclusion": bool}``);
  its mission is not read.

The areas become cells with `companion.areas.rasterise`. A file that cannot be
read is a `ChartError` of one line naming the file, the feature and what is wrong.

Examples
--------
>>> import json, tempfile, pathlib
>>> spec = GridSpec(rows=2, cols=2, cell_m=1.0, origin_lat=0.0, origin_lon=0.0)
>>> lat, lon = spec.cell_latlon((1, 1))
>>> doc = {"type": "Feature", "properties": {"radius_m": 0.2}, "geometry": {"type": "Point", "coordinates": [lon, lat]}}
>>> path = pathlib.Path(tempfile.mkdtemp()) / "rock.geojson"
>>> _ = path.write_text(json.dumps(doc))
>>> load_chart(path, spec).astype(int).tolist()
[[0, 0], [0, 1]]
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from companion.areas import Area, AreaError, rasterise
from companion.grid import GridSpec, MapFormatError, load_map

GEOJSON_SUFFIXES = frozenset({".geojson", ".json"})
QGC_PLAN_SUFFIX = ".plan"


class ChartError(MapFormatError):
    """A chart file that cannot be read; the message names the file, the feature and the problem."""


def is_area_file(path) -> bool:
    """Whether ``path`` holds areas (GeoJSON, QGC plan) rather than a grid."""
    suffix = Path(path).suffix.lower()
    return suffix in GEOJSON_SUFFIXES or suffix == QGC_PLAN_SUFFIX


def load_chart(path, spec: GridSpec) -> np.ndarray:
    """The blocked cells (True) of a chart file on ``spec``'s grid.

    Raises
    ------
    MapFormatError
        A grid file that cannot be read, or one of another size than ``spec``.
    ChartError
        An area file that cannot be read.
    """
    if is_area_file(path):
        return rasterise(read_areas(path), spec)
    grid = load_map(path)
    if grid.shape != spec.shape:
        raise MapFormatError(f"{path}: map is {grid.shape[0]} x {grid.shape[1]}, the grid is {spec.rows} x {spec.cols}")
    return grid


def read_areas(path) -> list[Area]:
    """The areas of a GeoJSON or QGroundControl ``.plan`` file (`ChartError` if it cannot be read)."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ChartError(f"{path}: no such chart file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ChartError(f"{path}: cannot read ({exc})") from None
    except json.JSONDecodeError as exc:
        raise ChartError(f"{path}: not JSON ({exc.msg} at line {exc.lineno} column {exc.colno})") from None
    if path.suffix.lower() == QGC_PLAN_SUFFIX:
        return _plan_areas(doc, path)
    return _geojson_areas(doc, path)


# ---- GeoJSON ------------------------------------------------------------------


def _geojson_areas(doc, path: Path) -> list[Area]:
    if not isinstance(doc, dict) or doc.get("type") not in ("FeatureCollection", "Feature"):
        raise ChartError(f"{path}: not a GeoJSON FeatureCollection or Feature")
    features = doc.get("features") if doc["type"] == "FeatureCollection" else [doc]
    if not isinstance(features, list):
        raise ChartError(f"{path}: \"features\" is not a list")
    areas: list[Area] = []
    for i, feature in enumerate(features):
        try:
            areas.extend(_feature_areas(feature))
        except AreaError as exc:
            raise ChartError(f"{path}: feature {i}: {exc}") from None
    return areas


def _feature_areas(feature) -> list[Area]:
    if not isinstance(feature, dict) or feature.get("type") != "Feature":
        raise AreaError("not a GeoJSON Feature")
    props = feature.get("properties") or {}
    geom = feature.get("geometry")
    if not isinstance(props, dict) or not isinstance(geom, dict):
        raise AreaError("\"properties\" or \"geometry\" is not an object")
    inclusion = props.get("inclusion", False)
    if not isinstance(inclusion, bool):
        raise AreaError(f"property \"inclusion\" is {inclusion!r}, not true or false")
    kind, coords = geom.get("type"), geom.get("coordinates")
    if kind == "Point":
        if "radius_m" not in props:
            raise AreaError("a Point needs a \"radius_m\" property (the circle's radius in metres)")
        return [Area.circle(_latlon(coords), props["radius_m"], inclusion)]
    if kind == "Polygon":
        return [_polygon(coords, inclusion)]
    if kind == "MultiPolygon":
        if not isinstance(coords, list):
            raise AreaError("MultiPolygon coordinates are not a list of polygons")
        return [_polygon(p, inclusion) for p in coords]
    raise AreaError(f"geometry type {kind!r} is not supported (Polygon, MultiPolygon, or Point with radius_m)")


def _latlon(position) -> tuple[float, float]:
    """A GeoJSON position ``[lon, lat(, alt)]`` as ``(lat, lon)``."""
    if not isinstance(position, list) or len(position) not in (2, 3):
        raise AreaError(f"position {position!r} is not [lon, lat]")
    return position[1], position[0]


def _polygon(rings, inclusion: bool) -> Area:
    if not isinstance(rings, list) or not rings or not all(isinstance(r, list) for r in rings):
        raise AreaError("Polygon coordinates are not a list of rings")
    shell, *holes = [[_latlon(p) for p in ring] for ring in rings]
    return Area.polygon(shell, inclusion, holes)


# ---- QGroundControl plan ------------------------------------------------------


def _plan_areas(doc, path: Path) -> list[Area]:
    if not isinstance(doc, dict) or doc.get("fileType") != "Plan":
        raise ChartError(f"{path}: not a QGroundControl plan (fileType is not \"Plan\")")
    fence = doc.get("geoFence", {})
    if not isinstance(fence, dict):
        raise ChartError(f"{path}: geoFence is not an object")
    areas: list[Area] = []
    for key, build in (("polygons", _plan_polygon), ("circles", _plan_circle)):
        entries = fence.get(key, [])
        if not isinstance(entries, list):
            raise ChartError(f"{path}: geoFence.{key} is not a list")
        for i, entry in enumerate(entries):
            try:
                if not isinstance(entry, dict):
                    raise AreaError("not an object")
                areas.append(build(entry, _inclusion(entry)))
            except AreaError as exc:
                raise ChartError(f"{path}: geoFence.{key}[{i}]: {exc}") from None
    return areas


def _inclusion(entry: dict) -> bool:
    inclusion = entry.get("inclusion")
    if not isinstance(inclusion, bool):
        raise AreaError(f"\"inclusion\" is {inclusion!r}, not true or false")
    return inclusion


def _plan_polygon(entry: dict, inclusion: bool) -> Area:
    vertices = entry.get("polygon")
    if not isinstance(vertices, list) or not all(isinstance(v, list) for v in vertices):
        raise AreaError("\"polygon\" is not a list of [lat, lon]")
    return Area.polygon(vertices, inclusion)


def _plan_circle(entry: dict, inclusion: bool) -> Area:
    circle = entry.get("circle")
    if not isinstance(circle, dict) or not isinstance(circle.get("center"), list) or "radius" not in circle:
        raise AreaError("\"circle\" is not {\"center\": [lat, lon], \"radius\": m}")
    return Area.circle(circle["center"], circle["radius"], inclusion)
