"""The fleet as Foxglove topics: shoal payloads into well-known Foxglove schemas, served live and recorded to MCAP.

Topics, with the `foxglove-sdk`'s well-known schemas so that Foxglove's panels
read them without configuration::

    /fish/<id>/pose     foxglove.LocationFix   lat, lon, altitude = -depth (Map panel)
    /fish/<id>/plan     foxglove.GeoJSON       the plan's waypoints as a LineString and the goal as a
                                               Point, lon/lat; no features once the fish has arrived
    /fish/<id>/status   JSON                   state, detail, replans, rejected, skipped, link counters
    /tf                 foxglove.FrameTransforms  frame ``fish<id>`` in frame ``grid``, per pose
    /scene              foxglove.SceneUpdate   each fish, its planned track, charted and reported obstacles
    /chart              foxglove.Grid          the occupancy the fish plan on: 0 free, 1 charted,
                                               2 found by a sonar (field ``occupancy``, and RGBA)

Frame ``grid`` is the fleet's grid in local metres, x east, y north, z up
(the 3D panel's convention), its origin at the grid's north-west corner: cell
(row r, col c) has its centre at x = (c + 0.5) cell_m, y = -(r + 0.5) cell_m.
The 3D topics need the grid (a fleet config); the others do not.

Every message is stamped (and logged at) its payload's ``stamp``, the fleet
clock: the vehicles' UNIX time, which the emulator's MCAP truth is stamped on
too, so the two recordings of a run line up. The conversions are pure
functions; `FoxgloveSink` owns the SDK context, its channels, the WebSocket
server and the MCAP writer.
"""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path

import foxglove
import numpy as np
from foxglove.channels import (
    FrameTransformsChannel,
    GeoJsonChannel,
    GridChannel,
    LocationFixChannel,
    SceneUpdateChannel,
)
from foxglove.messages import (
    ArrowPrimitive,
    Color,
    CubePrimitive,
    FrameTransform,
    FrameTransforms,
    GeoJson,
    Grid,
    LinePrimitive,
    LocationFix,
    PackedElementField,
    PackedElementFieldNumericType,
    Point3,
    Pose,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    Timestamp,
    Vector2,
    Vector3,
)

from companion import bus as busmod
from companion.fleetview import FleetView, rejected_count
from companion.grid import GridSpec

log = logging.getLogger(__name__)

GRID_FRAME = "grid"
DEFAULT_PORT = 8765
FREE, CHARTED, SONAR = 0, 1, 2  # the values of the /chart grid's occupancy field
_RGBA = {FREE: (0, 0, 0, 0), CHARTED: (90, 90, 90, 255), SONAR: (217, 130, 43, 255)}
_PALETTE = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f",
            "#bcbd22", "#17becf")  # matplotlib's tab10, as the PNG figures colour the fish
STATUS_JSON_SCHEMA = {
    "type": "object",
    "properties": {"state": {"type": "string"}, "detail": {"type": "string"}, "replans": {"type": "integer"},
                   "rejected": {"type": "integer"}, "skipped": {"type": "integer"}, "link": {"type": "object"}},
}


def fish_colour(fish: int) -> str:
    """The fish's colour as ``#rrggbb``.

    >>> fish_colour(1), fish_colour(11)
    ('#1f77b4', '#1f77b4')
    """
    return _PALETTE[(fish - 1) % len(_PALETTE)]


def _color(hex_rgb: str, a: float = 1.0) -> Color:
    r, g, b = (int(hex_rgb[i:i + 2], 16) / 255 for i in (1, 3, 5))
    return Color(r=r, g=g, b=b, a=a)


def nanoseconds(stamp_s: float) -> int:
    """A fleet-clock stamp (UNIX seconds) as an MCAP log time.

    >>> nanoseconds(1.5)
    1500000000
    """
    return round(stamp_s * 1e9)


def local_xyz(spec: GridSpec, lat: float, lon: float, depth_m: float) -> tuple[float, float, float]:
    """A position in frame ``grid``: east, north, up (metres).

    >>> g = GridSpec(rows=3, cols=3, cell_m=2.0, origin_lat=33.8, origin_lon=-118.4)
    >>> [round(v, 6) for v in local_xyz(g, *g.cell_latlon((1, 2)), 2.0)]
    [5.0, -3.0, -2.0]
    """
    north, east = spec.latlon_to_ne(lat, lon)
    return east, north, -depth_m


def yaw_quaternion(heading_deg: float | None) -> Quaternion:
    """The rotation of a fish heading ``heading_deg`` (clockwise from north) about frame ``grid``'s z axis."""
    yaw = math.radians(90.0 - (heading_deg or 0.0))  # x east, y north: counter-clockwise from east
    return Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))


def location_fix(pose: dict) -> LocationFix:
    """A ``shoal.pose/1`` payload as a LocationFix: altitude is minus the depth, heading in radians."""
    heading = pose.get("heading")
    return LocationFix(
        timestamp=Timestamp.from_epoch_secs(pose["stamp"]), frame_id=f"fish{pose['fish']}",
        latitude=pose["lat"], longitude=pose["lon"], altitude=-float(pose.get("depth") or 0.0),
        heading=None if heading is None else math.radians(heading), color=_color(fish_colour(pose["fish"])))


def plan_geojson(plan: dict) -> dict:
    """A ``shoal.plan/1`` payload as a GeoJSON FeatureCollection (lon, lat order, as GeoJSON wants).

    A moving plan has its waypoints as a LineString and its goal as a Point; a
    fish that holds keeps only its goal; one that arrived has no features (the
    Map panel clears its line).

    >>> p = {"fish": 1, "seq": 7, "status": "planned", "goal": [0, 1],
    ...      "waypoints": [{"lat": 1.0, "lon": 2.0}, {"lat": 1.0, "lon": 2.5}]}
    >>> [f["geometry"] for f in plan_geojson(p)["features"]]
    [{'type': 'LineString', 'coordinates': [[2.0, 1.0], [2.5, 1.0]]}, {'type': 'Point', 'coordinates': [2.5, 1.0]}]
    >>> plan_geojson({**p, "status": "reached"})["features"]
    []
    """
    features = []
    style = {"color": fish_colour(plan["fish"])}
    wps = [[w["lon"], w["lat"]] for w in plan.get("waypoints", [])]
    if plan["status"] == busmod.MOVING and len(wps) >= 2:
        features.append({"type": "Feature", "geometry": {"type": "LineString", "coordinates": wps},
                         "properties": {"name": f"fish {plan['fish']} plan {plan['seq']}", "style": style}})
    if plan["status"] != "reached" and wps:
        features.append({"type": "Feature", "geometry": {"type": "Point", "coordinates": wps[-1]},
                         "properties": {"name": f"fish {plan['fish']} goal {plan['goal']}", "style": style}})
    return {"type": "FeatureCollection", "features": features}


def status_message(status: dict) -> dict:
    """A ``shoal.status/1`` payload as the JSON of ``/fish/<id>/status``."""
    return {"state": status.get("state", ""), "detail": status.get("detail", ""),
            "replans": int(status.get("replans", 0)), "rejected": rejected_count(status) or 0,
            "skipped": int(status.get("sonar_skipped", 0)), "link": status.get("link") or {}}


def fish_transform(spec: GridSpec, pose: dict) -> FrameTransform:
    """Frame ``fish<id>`` in frame ``grid``: where the fish is and which way it heads."""
    x, y, z = local_xyz(spec, pose["lat"], pose["lon"], float(pose.get("depth") or 0.0))
    return FrameTransform(timestamp=Timestamp.from_epoch_secs(pose["stamp"]), parent_frame_id=GRID_FRAME,
                          child_frame_id=f"fish{pose['fish']}", translation=Vector3(x=x, y=y, z=z),
                          rotation=yaw_quaternion(pose.get("heading")))


def occupancy(chart: np.ndarray | None, shape: tuple[int, int], found) -> np.ndarray:
    """The /chart values per cell, rows south first (the Grid message's y grows northwards from its corner).

    >>> occupancy(np.array([[True, False], [False, False]]), (2, 2), {(1, 1)}).tolist()
    [[0, 2], [1, 0]]
    """
    occ = np.zeros(shape, np.uint8)
    if chart is not None:
        occ[np.asarray(chart, bool)] = CHARTED
    for r, c in found:
        if 0 <= r < shape[0] and 0 <= c < shape[1] and occ[r, c] == FREE:
            occ[r, c] = SONAR
    return occ[::-1]


def chart_grid(spec: GridSpec, chart: np.ndarray | None, found, stamp_s: float) -> Grid:
    """The occupancy the fish plan on as a Grid in frame ``grid``: its corner at the grid's south-west corner."""
    occ = occupancy(chart, spec.shape, found)
    rgba = np.array([_RGBA[v] for v in range(3)], np.uint8)[occ]
    cells = np.concatenate([occ[..., None], rgba], axis=2)  # occupancy, red, green, blue, alpha
    u8 = PackedElementFieldNumericType.Uint8
    fields = [PackedElementField(name=n, offset=i, type=u8) for i, n in enumerate(("occupancy", "red", "green",
                                                                                       "blue", "alpha"))]
    return Grid(timestamp=Timestamp.from_epoch_secs(stamp_s), frame_id=GRID_FRAME,
                pose=Pose(position=Vector3(x=0.0, y=-spec.rows * spec.cell_m, z=-spec.depth_m),
                          orientation=Quaternion(w=1.0)),
                column_count=spec.cols, cell_size=Vector2(x=spec.cell_m, y=spec.cell_m),
                row_stride=spec.cols * 5, cell_stride=5, fields=fields, data=cells.tobytes())


def _cubes(spec: GridSpec, cells, colour: Color) -> list[CubePrimitive]:
    size = Vector3(x=spec.cell_m, y=spec.cell_m, z=spec.cell_m / 2)
    out = []
    for r, c in sorted(cells):
        north, east = spec.cell_center_ne((r, c))
        out.append(CubePrimitive(pose=Pose(position=Vector3(x=east, y=north, z=-spec.depth_m),
                                           orientation=Quaternion(w=1.0)), size=size, color=colour))
    return out


def scene_update(spec: GridSpec, chart: np.ndarray | None, view: FleetView, stamp_s: float) -> SceneUpdate:
    """The whole 3D scene: an arrow per fish (in its own frame), its planned track, the obstacles."""
    ts = Timestamp.from_epoch_secs(stamp_s)
    entities = []
    charted = [] if chart is None else list(zip(*np.nonzero(chart)))
    entities.append(SceneEntity(timestamp=ts, frame_id=GRID_FRAME, id="obstacles/charted",
                                cubes=_cubes(spec, charted, _color("#5a5a5a"))))
    entities.append(SceneEntity(timestamp=ts, frame_id=GRID_FRAME, id="obstacles/reported",
                                cubes=_cubes(spec, view.obstacles, _color("#d9822b"))))
    for fid, v in sorted(view.fish.items()):
        colour = _color(fish_colour(fid))
        if v.pose is not None:
            arrow = ArrowPrimitive(pose=Pose(position=Vector3(), orientation=Quaternion(w=1.0)),
                                   shaft_length=0.6 * spec.cell_m, shaft_diameter=0.15 * spec.cell_m,
                                   head_length=0.3 * spec.cell_m, head_diameter=0.35 * spec.cell_m, color=colour)
            entities.append(SceneEntity(timestamp=ts, frame_id=f"fish{fid}", id=f"fish/{fid}", frame_locked=True,
                                        arrows=[arrow]))
        moving = v.plan is not None and v.plan["status"] == busmod.MOVING
        points = [Point3(**dict(zip("xyz", local_xyz(spec, w["lat"], w["lon"], w["depth"]))))
                  for w in (v.plan or {}).get("waypoints", [])] if moving else []
        entities.append(SceneEntity(timestamp=ts, frame_id=GRID_FRAME, id=f"plan/{fid}",
                                    lines=[LinePrimitive(points=points, thickness=0.1 * spec.cell_m, color=colour,
                                                         pose=Pose(orientation=Quaternion(w=1.0)))]
                                    if len(points) >= 2 else []))
    return SceneUpdate(entities=entities)


def json_channel(topic: str, name: str, json_schema: dict, ctx: foxglove.Context) -> foxglove.Channel:
    """A channel of JSON messages whose schema has a name (Foxglove's panels show it)."""
    schema = foxglove.Schema(name=name, encoding="jsonschema", data=json.dumps(json_schema).encode())
    return foxglove.Channel(topic, schema=schema, message_encoding="json", context=ctx)


def open_mcap(path: Path, ctx: foxglove.Context):
    """An MCAP writer on ``path`` (replaced if it exists); an OSError that names the file."""
    try:
        return foxglove.open_mcap(path, allow_overwrite=True, context=ctx)
    except OSError as exc:
        raise OSError(f"cannot write {path}: {exc}") from None


class FoxgloveSink:
    """The fleet's Foxglove topics, served on a WebSocket and/or written to an MCAP file.

    Parameters
    ----------
    spec, chart
        The fleet's grid and its chart (None: only the per-fish topics, no 3D ones).
    fish_ids
        Fish whose topics are advertised from the start; others get theirs when first heard.
    serve
        ``(host, port)`` of the Foxglove WebSocket server (port 0: any free port, see `port`), or None.
    mcap_path
        The MCAP file to write (replaced if it exists), or None.
    """

    def __init__(self, spec: GridSpec | None, chart: np.ndarray | None, fish_ids=(), *,
                 serve: tuple[str, int] | None = None, mcap_path: Path | None = None):
        self.spec, self.chart = spec, chart
        self.ctx = foxglove.Context()
        self.writer = open_mcap(mcap_path, self.ctx) if mcap_path else None
        self._fish: dict[int, tuple] = {}
        self._stamp: float | None = None  # the latest fleet-clock stamp heard: when /scene and /chart are
        if spec is not None:
            self.tf = FrameTransformsChannel("/tf", context=self.ctx)
            self.scene = SceneUpdateChannel("/scene", context=self.ctx)
            self.grid = GridChannel("/chart", context=self.ctx)
        for fid in fish_ids:
            self._channels(fid)
        self.server = None
        if serve is not None:
            self.server = foxglove.start_server(name="shoal", host=serve[0], port=serve[1], context=self.ctx)

    @property
    def port(self) -> int | None:
        """The WebSocket server's port, None without one."""
        return None if self.server is None else self.server.port

    def _channels(self, fid: int) -> tuple:
        if fid not in self._fish:
            base = f"/fish/{fid}"
            self._fish[fid] = (LocationFixChannel(f"{base}/pose", context=self.ctx),
                               GeoJsonChannel(f"{base}/plan", context=self.ctx),
                               json_channel(f"{base}/status", "shoal.status", STATUS_JSON_SCHEMA, self.ctx))
        return self._fish[fid]

    def on_message(self, msg: busmod.Message) -> None:
        """Log one bus message on its topics (liveliness and obstacle reports go into the scene)."""
        d = msg.data
        if msg.topic not in ("pose", "plan", "status") or d is None:
            return
        pose_ch, plan_ch, status_ch = self._channels(msg.fish)
        t = nanoseconds(d["stamp"])
        self._stamp = max(self._stamp or d["stamp"], d["stamp"])
        if msg.topic == "pose":
            pose_ch.log(location_fix(d), log_time=t)
            if self.spec is not None:
                self.tf.log(FrameTransforms(transforms=[fish_transform(self.spec, d)]), log_time=t)
        elif msg.topic == "plan":
            plan_ch.log(GeoJson(geojson=json.dumps(plan_geojson(d))), log_time=t)
        else:
            status_ch.log(status_message(d), log_time=t)

    def refresh(self, view: FleetView) -> None:
        """The whole scene and chart again (a client that joins later sees them too)."""
        if self.spec is None or self._stamp is None:
            return
        t = nanoseconds(self._stamp)
        self.scene.log(scene_update(self.spec, self.chart, view, self._stamp), log_time=t)
        self.grid.log(chart_grid(self.spec, self.chart, view.obstacles, self._stamp), log_time=t)

    def close(self) -> None:
        """Stop serving and finish the MCAP file (its summary and index are written here)."""
        if self.server is not None:
            self.server.stop()
            self.server = None
        if self.writer is not None:
            self.writer.close()
            self.writer = None
