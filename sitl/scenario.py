"""Scenario files: the water the emulated fish swim in, validated once at load.

A scenario is a TOML file (``config/scenarios/*.toml``) with these tables; every
error names the file and the field (``paper30.toml: fish[1].start: ...``):

``[grid]``
    rows, cols, cell_m, origin = [lat, lon] of the north-west corner, depth_m
    (read by `companion.config.parse_grid`, the same reader as the fleet config).
``[obstacles]``
    The static obstacles, which are also on the chart a companion is given. Any
    union of ``map`` (a MovingAI ``.map`` or ``.npy`` file, relative to the
    scenario file), ``cells = [[r, c], ...]``, ``rects = [[r0, c0, r1, c1], ...]``
    (inclusive corners) and ``density`` (0..1) with ``seed`` (random cells; the
    fish start cells and their neighbours are kept free).
``[[uncharted]]``
    Obstacles in the water but not on the chart: ``cells`` and/or ``rects``.
``[[moving]]``
    A moving obstacle: ``cells = [[r, c], ...]``, a closed loop through the cell
    centres travelled at ``speed_mps``; it occupies the cell its centre is in.
``[[fish]]``
    ``id`` (the MAVLink sysid), ``start = [r, c]``, ``speed_mps`` (0.8, like
    ArduSub), ``turn_rate_dps`` (90), ``heading_deg`` (0 = north), a
    ``sonar`` table: ``range_m`` (5), ``fov_deg`` (120), ``sectors`` (24, at most
    72), ``rate_hz`` (5), ``min_m`` (0.1); and optionally a MAVLink 2 signing key,
    ``signing_key_file = PATH`` (hex, mode 0600) or ``signing_key_env = NAME``,
    the same keys as the fleet config; ``fence = PATH``: a geofence the vehicle
    holds from the start (a GeoJSON or QGroundControl ``.plan`` file, relative
    to the scenario file; `companion.charts`), as if a ground station had
    uploaded it; ``clock_offset_s``: added to the UNIX time the vehicle reports
    (SYSTEM_TIME and every time stamp), as a vehicle whose GPS time is off;
    ``glitches = [[t, duration_s, north_m, east_m], ...]``: from sim time t for
    duration_s the reported position (GLOBAL_POSITION_INT, LOCAL_POSITION_NED)
    is off by north_m, east_m, as in a GPS or EKF glitch; the fish itself does
    not move.
``[link]``
    Faults on every fish's link: ``loss`` (probability that each message, in
    either direction, is dropped), ``latency_ms`` (one-way delay, wall clock,
    each direction), ``silent = [[id, t1, t2], ...]`` (fish ``id`` sends nothing
    and ignores everything from sim time t1 to t2 seconds), ``seed``.
``[mission]``
    ``request_int`` (false: ask for items with the legacy MISSION_REQUEST like
    ArduSub; true: MISSION_REQUEST_INT), ``max_items`` (700),
    ``acceptance_radius_m`` (0.25 * cell_m), ``upload_timeout_s`` (8, wall
    clock: an upload with no valid item for this long is cancelled).
``[sim]``
    ``ekf_origin_delay_s`` (sim seconds until the position is valid; real ArduSub
    SITL takes about 40 s; default 3), ``auto_refused_s`` (sim seconds from the
    start during which AUTO is refused with MAV_RESULT_FAILED although the
    position is valid, as ArduSub refuses it while its EKF's position is not good
    enough; default 0), ``physics_hz`` (20), ``log_hz`` (10).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from companion.config import ConfigError, Table, load_toml, parse_grid, read_key
from companion.charts import ChartError, read_areas
from companion.fence import FenceError, fence_items
from companion.grid import Cell, GridSpec, MapFormatError, load_map, random_grid
from companion.mavlink.mission import MissionItem

MAX_SECTORS = 72  # OBSTACLE_DISTANCE.distances has 72 entries

__all__ = [
    "ConfigError",
    "FishConfig",
    "LinkConfig",
    "MissionConfig",
    "MovingObstacle",
    "Scenario",
    "SimConfig",
    "SonarConfig",
    "load_scenario",
]


@dataclass(frozen=True)
class SonarConfig:
    """A forward-looking sector sonar (see `sitl.sonar` for the angle convention)."""

    range_m: float = 5.0
    fov_deg: float = 120.0
    sectors: int = 24
    rate_hz: float = 5.0
    min_m: float = 0.1


@dataclass(frozen=True)
class FishConfig:
    """One emulated fish; ``id`` is its MAVLink system id."""

    id: int
    start: Cell
    speed_mps: float = 0.8
    turn_rate_dps: float = 90.0
    heading_deg: float = 0.0
    sonar: SonarConfig = field(default_factory=SonarConfig)
    signing_key: bytes | None = field(default=None, repr=False)
    fence: tuple[MissionItem, ...] = ()
    clock_offset_s: float = 0.0
    glitches: tuple[tuple[float, float, float, float], ...] = ()

    def glitch_at(self, t_s: float) -> tuple[float, float]:
        """How far (north, east, metres) the reported position is off at sim time ``t_s``.

        >>> FishConfig(1, (0, 0), glitches=((10.0, 1.0, 5.0, 0.0),)).glitch_at(10.5)
        (5.0, 0.0)
        """
        for t, d, n, e in self.glitches:
            if t <= t_s < t + d:
                return n, e
        return 0.0, 0.0


@dataclass(frozen=True)
class MovingObstacle:
    """An obstacle that loops through ``cells`` (closed polyline of cell centres) at ``speed_mps``."""

    cells: tuple[Cell, ...]
    speed_mps: float


@dataclass(frozen=True)
class LinkConfig:
    """Faults injected on every fish's MAVLink link."""

    loss: float = 0.0
    latency_ms: float = 0.0
    silent: tuple[tuple[int, float, float], ...] = ()
    seed: int = 0

    def silent_at(self, fish_id: int, t_s: float) -> bool:
        """Whether fish ``fish_id`` is silent at sim time ``t_s``.

        >>> LinkConfig(silent=((2, 10.0, 20.0),)).silent_at(2, 15.0)
        True
        """
        return any(fid == fish_id and t1 <= t_s < t2 for fid, t1, t2 in self.silent)


@dataclass(frozen=True)
class MissionConfig:
    """Vehicle-side mission protocol options."""

    request_int: bool = False
    max_items: int = 700
    acceptance_radius_m: float = 0.25
    upload_timeout_s: float = 8.0


@dataclass(frozen=True)
class SimConfig:
    """Simulation timing, in sim seconds."""

    ekf_origin_delay_s: float = 3.0
    auto_refused_s: float = 0.0
    physics_hz: float = 20.0
    log_hz: float = 10.0


@dataclass(frozen=True, eq=False)
class Scenario:
    """A validated scenario file; ``chart`` is what a companion is told, ``uncharted`` is not."""

    source: str
    grid: GridSpec
    chart: np.ndarray
    uncharted: np.ndarray
    moving: tuple[MovingObstacle, ...]
    fish: tuple[FishConfig, ...]
    link: LinkConfig
    mission: MissionConfig
    sim: SimConfig

    @property
    def blocked(self) -> np.ndarray:
        """All static obstacles in the water: charted or not."""
        return self.chart | self.uncharted


# --------------------------------------------------------------------------
# Loading
# --------------------------------------------------------------------------

_TOP_KEYS = {"grid", "obstacles", "uncharted", "moving", "fish", "link", "mission", "sim"}


def load_scenario(path) -> Scenario:
    """Read and validate a scenario file.

    Raises
    ------
    ConfigError
        If the file is missing, not TOML, or any field is wrong; the message
        names the file and the field.
    """
    t = load_toml(path)
    _only(t, _TOP_KEYS)
    _only(t.table("grid", required=True), {"rows", "cols", "cell_m", "origin", "depth_m"})
    grid = parse_grid(t)
    fish = _parse_fleet(t, grid)
    starts = [f.start for f in fish]
    chart = _parse_obstacles(t.table("obstacles"), grid, starts)
    uncharted = np.zeros(grid.shape, dtype=bool)
    for u in t.tables("uncharted"):
        _only(u, {"cells", "rects"})
        uncharted |= _cells_and_rects(u, grid)
    _check_starts_free(t, fish, chart, uncharted)
    return Scenario(
        source=str(path),
        grid=grid,
        chart=chart,
        uncharted=uncharted & ~chart,
        moving=tuple(_parse_moving(m, grid) for m in t.tables("moving")),
        fish=fish,
        link=_parse_link(t.table("link"), {f.id for f in fish}),
        mission=_parse_mission(t.table("mission"), grid),
        sim=_parse_sim(t.table("sim")),
    )


def _only(t: Table, allowed: set[str]) -> None:
    """Reject unknown keys, so that a typo is an error and not a silent default."""
    for key in t.data:
        if key not in allowed:
            raise t.error(key, f"unknown field (expected one of {sorted(allowed)})")


def _parse_obstacles(o: Table, grid: GridSpec, starts: list[Cell]) -> np.ndarray:
    _only(o, {"map", "cells", "rects", "density", "seed"})
    blocked = np.zeros(grid.shape, dtype=bool)
    if o.has("map"):
        map_path = o.path("map")
        try:
            chart = load_map(map_path)
        except MapFormatError as exc:
            raise o.error("map", str(exc)) from None
        if chart.shape != grid.shape:
            raise o.error("map", f"{map_path} is {chart.shape[0]} x {chart.shape[1]}, the grid {grid.rows} x {grid.cols}")
        blocked |= chart
    blocked |= _cells_and_rects(o, grid)
    if o.has("density"):
        density = o.float("density", lo=0.0, hi=0.9)
        rng = np.random.default_rng(o.int("seed", 0, lo=0))
        random = random_grid(grid.rows, grid.cols, density, rng)
        for r, c in starts:  # keep every start and its neighbours free
            random[max(r - 1, 0) : r + 2, max(c - 1, 0) : c + 2] = False
        blocked |= random
    return blocked


def _cells_and_rects(t: Table, grid: GridSpec) -> np.ndarray:
    blocked = np.zeros(grid.shape, dtype=bool)
    for r, c in t.cells("cells", grid, default=[]):
        blocked[r, c] = True
    for i, rect in enumerate(t.list("rects", [])):
        key = f"rects[{i}]"
        if not (isinstance(rect, list) and len(rect) == 4 and all(isinstance(v, int) for v in rect)):
            raise t.error(key, f"expected [row0, col0, row1, col1] of integers, got {rect!r}")
        r0, c0 = t.check_cell(key, rect[:2], grid)
        r1, c1 = t.check_cell(key, rect[2:], grid)
        if r1 < r0 or c1 < c0:
            raise t.error(key, f"the second corner must be south-east of the first, got {rect!r}")
        blocked[r0 : r1 + 1, c0 : c1 + 1] = True
    return blocked


def _parse_fleet(t: Table, grid: GridSpec) -> tuple[FishConfig, ...]:
    tables = t.tables("fish")
    if not tables:
        raise t.error("fish", "a scenario needs at least one [[fish]]")
    fish = [_parse_fish(f, grid) for f in tables]
    seen: dict = {}
    for f, tab in zip(fish, tables):
        if f.id in seen:
            raise tab.error("id", f"fish id {f.id} is used twice")
        if f.start in seen.values():
            raise tab.error("start", f"cell {list(f.start)} is another fish's start")
        seen[f.id] = f.start
    return tuple(fish)


def _parse_fish(f: Table, grid: GridSpec) -> FishConfig:
    _only(f, {"id", "start", "speed_mps", "turn_rate_dps", "heading_deg", "sonar", "signing_key_file", "signing_key_env",
              "fence", "clock_offset_s", "glitches"})
    d = FishConfig(id=1, start=(0, 0))
    return FishConfig(
        id=f.int("id", lo=1, hi=254),
        start=f.cell("start", grid),
        speed_mps=f.float("speed_mps", d.speed_mps, lo=0.01, hi=20.0),
        turn_rate_dps=f.float("turn_rate_dps", d.turn_rate_dps, lo=1.0, hi=3600.0),
        heading_deg=f.float("heading_deg", d.heading_deg, lo=-360.0, hi=360.0) % 360.0,
        sonar=_parse_sonar(f.table("sonar")),
        signing_key=read_key(f, "signing_key", exact_len=32),
        fence=_parse_fence(f),
        clock_offset_s=f.float("clock_offset_s", 0.0, lo=-86400.0, hi=86400.0),
        glitches=_parse_glitches(f),
    )


def _parse_glitches(f: Table) -> tuple[tuple[float, float, float, float], ...]:
    out = []
    for i, g in enumerate(f.list("glitches", [])):
        ok = isinstance(g, list) and len(g) == 4 and all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in g)
        if not ok or g[0] < 0 or g[1] <= 0 or max(abs(g[2]), abs(g[3])) > 10_000:
            raise f.error(f"glitches[{i}]", f"expected [t_s >= 0, duration_s > 0, north_m, east_m], got {g!r}")
        out.append(tuple(float(v) for v in g))
    return tuple(out)


def _parse_fence(f: Table) -> tuple[MissionItem, ...]:
    """``fence = PATH``: the fence items of the areas in a GeoJSON or QGroundControl plan file."""
    path = f.path("fence", None)
    if path is None:
        return ()
    try:
        return tuple(fence_items(read_areas(path)))
    except (ChartError, FenceError) as exc:
        raise f.error("fence", str(exc)) from None


def _parse_sonar(s: Table) -> SonarConfig:
    _only(s, {"range_m", "fov_deg", "sectors", "rate_hz", "min_m"})
    d = SonarConfig()
    sonar = SonarConfig(
        range_m=s.float("range_m", d.range_m, lo=0.1, hi=600.0),
        fov_deg=s.float("fov_deg", d.fov_deg, lo=1.0, hi=360.0),
        sectors=s.int("sectors", d.sectors, lo=1, hi=MAX_SECTORS),
        rate_hz=s.float("rate_hz", d.rate_hz, lo=0.0, hi=50.0),
        min_m=s.float("min_m", d.min_m, lo=0.0, hi=10.0),
    )
    if sonar.min_m >= sonar.range_m:
        raise s.error("min_m", f"must be below range_m ({sonar.range_m}), got {sonar.min_m}")
    return sonar


def _check_starts_free(t: Table, fish, chart: np.ndarray, uncharted: np.ndarray) -> None:
    for i, f in enumerate(fish):
        r, c = f.start
        if chart[r, c] or uncharted[r, c]:
            kind = "an obstacle" if chart[r, c] else "an uncharted obstacle"
            raise ConfigError(f"{t.source}: fish[{i}].start: cell {[r, c]} is {kind}")


def _parse_moving(m: Table, grid: GridSpec) -> MovingObstacle:
    _only(m, {"cells", "speed_mps"})
    cells = m.cells("cells", grid)
    if not cells:
        raise m.error("cells", "a moving obstacle needs at least one cell")
    return MovingObstacle(cells=tuple(cells), speed_mps=m.float("speed_mps", 0.5, lo=0.0, hi=20.0))


def _parse_link(k: Table, fish_ids: set[int]) -> LinkConfig:
    _only(k, {"loss", "latency_ms", "silent", "seed"})
    silent = []
    for i, entry in enumerate(k.list("silent", [])):
        key = f"silent[{i}]"
        ok = isinstance(entry, list) and len(entry) == 3 and all(
            isinstance(v, (int, float)) and not isinstance(v, bool) for v in entry
        )
        if not ok or entry[0] not in fish_ids or not (0 <= entry[1] < entry[2]):
            raise k.error(key, f"expected [fish_id, t1_s, t2_s] with a known fish and 0 <= t1 < t2, got {entry!r}")
        silent.append((int(entry[0]), float(entry[1]), float(entry[2])))
    return LinkConfig(
        loss=k.float("loss", 0.0, lo=0.0, hi=0.95),
        latency_ms=k.float("latency_ms", 0.0, lo=0.0, hi=10_000.0),
        silent=tuple(silent),
        seed=k.int("seed", 0, lo=0),
    )


def _parse_mission(m: Table, grid: GridSpec) -> MissionConfig:
    _only(m, {"request_int", "max_items", "acceptance_radius_m", "upload_timeout_s"})
    return MissionConfig(
        request_int=m.bool("request_int", False),
        max_items=m.int("max_items", MissionConfig.max_items, lo=2, hi=65_000),
        acceptance_radius_m=m.float("acceptance_radius_m", 0.25 * grid.cell_m, lo=0.01, hi=100.0),
        upload_timeout_s=m.float("upload_timeout_s", MissionConfig.upload_timeout_s, lo=0.1, hi=600.0),
    )


def _parse_sim(s: Table) -> SimConfig:
    _only(s, {"ekf_origin_delay_s", "auto_refused_s", "physics_hz", "log_hz"})
    d = SimConfig()
    return SimConfig(
        ekf_origin_delay_s=s.float("ekf_origin_delay_s", d.ekf_origin_delay_s, lo=0.0, hi=3600.0),
        auto_refused_s=s.float("auto_refused_s", d.auto_refused_s, lo=0.0, hi=86400.0),
        physics_hz=s.float("physics_hz", d.physics_hz, lo=1.0, hi=1000.0),
        log_hz=s.float("log_hz", d.log_hz, lo=0.1, hi=1000.0),
    )

