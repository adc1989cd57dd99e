"""Typed configuration: TOML files validated once, at load, with errors that name file, field and value.

The readers here (`Table`) are shared by the companion's fleet config and the
emulator's scenario files, so both report bad input the same way::

    config/fleet.toml: grid.rows: expected a positive integer, got -3
"""

from __future__ import annotations

import math
import os
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from companion.grid import Cell, GridSpec


class ConfigError(ValueError):
    """A configuration or scenario file that cannot be used; the message names file, field and value."""


_MISSING = object()


class Table:
    """A TOML table with typed, validating getters that name ``file: dotted.field`` on error."""

    def __init__(self, data: dict, source: str, prefix: str = ""):
        self.data = data
        self.source = source
        self.prefix = prefix

    def where(self, key: str) -> str:
        return f"{self.source}: {self.prefix}{key}"

    def error(self, key: str, message: str) -> ConfigError:
        return ConfigError(f"{self.where(key)}: {message}")

    def has(self, key: str) -> bool:
        return key in self.data

    def _get(self, key: str, default: Any) -> Any:
        if key in self.data:
            return self.data[key]
        if default is _MISSING:
            raise self.error(key, "required field is missing")
        return default

    def table(self, key: str, required: bool = False) -> Table:
        value = self._get(key, _MISSING if required else {})
        if not isinstance(value, dict):
            raise self.error(key, f"expected a table, got {value!r}")
        return Table(value, self.source, f"{self.prefix}{key}.")

    def tables(self, key: str) -> list[Table]:
        value = self._get(key, [])
        if not isinstance(value, list) or not all(isinstance(v, dict) for v in value):
            raise self.error(key, "expected an array of tables ([[...]])")
        return [Table(v, self.source, f"{self.prefix}{key}[{i}].") for i, v in enumerate(value)]

    def str(self, key: str, default: Any = _MISSING, choices=None) -> str:
        value = self._get(key, default)
        if not isinstance(value, str):
            raise self.error(key, f"expected a string, got {value!r}")
        if choices is not None and value not in choices:
            raise self.error(key, f"expected one of {sorted(choices)}, got {value!r}")
        return value

    def bool(self, key: str, default: Any = _MISSING) -> bool:
        value = self._get(key, default)
        if not isinstance(value, bool):
            raise self.error(key, f"expected true or false, got {value!r}")
        return value

    def int(self, key: str, default: Any = _MISSING, lo: int | None = None, hi: int | None = None) -> int:
        value = self._get(key, default)
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.error(key, f"expected an integer, got {value!r}")
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            raise self.error(key, f"expected an integer in [{lo}, {hi}], got {value}")
        return value

    def float(self, key: str, default: Any = _MISSING, lo: float | None = None, hi: float | None = None) -> float:
        value = self._get(key, default)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise self.error(key, f"expected a finite number, got {value!r}")
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            raise self.error(key, f"expected a number in [{lo}, {hi}], got {value}")
        return float(value)

    def list(self, key: str, default: Any = _MISSING) -> list:
        value = self._get(key, default)
        if not isinstance(value, list):
            raise self.error(key, f"expected an array, got {value!r}")
        return value

    def cell(self, key: str, spec: GridSpec | None = None, default: Any = _MISSING) -> Cell:
        value = self._get(key, default)
        return self.check_cell(key, value, spec)

    def check_cell(self, key: str, value: Any, spec: GridSpec | None) -> Cell:
        if (
            not isinstance(value, (list, tuple))
            or len(value) != 2
            or not all(isinstance(v, int) and not isinstance(v, bool) for v in value)
        ):
            raise self.error(key, f"expected a cell [row, col] of integers, got {value!r}")
        cell = (value[0], value[1])
        if spec is not None and not spec.contains(cell):
            raise self.error(key, f"cell {list(cell)} is off the {spec.rows} x {spec.cols} grid")
        return cell

    def cells(self, key: str, spec: GridSpec | None = None, default: Any = _MISSING) -> list[Cell]:
        value = self.list(key, default)
        return [self.check_cell(f"{key}[{i}]", v, spec) for i, v in enumerate(value)]

    def path(self, key: str, default: Any = _MISSING) -> Path | None:
        """A file path, relative to the directory of the config file."""
        value = self._get(key, default)
        if value is None:
            return None
        if not isinstance(value, str) or not value:
            raise self.error(key, f"expected a file path, got {value!r}")
        p = Path(value)
        if not p.is_absolute():
            p = Path(self.source).parent / p
        if not p.exists():
            raise self.error(key, f"file {str(p)!r} does not exist")
        return p


def load_toml(path) -> Table:
    """Read a TOML file into a `Table`; a missing or malformed file is a `ConfigError`."""
    path = Path(path)
    try:
        with path.open("rb") as f:
            return Table(tomllib.load(f), str(path))
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read ({exc.strerror})") from None


def parse_grid(t: Table) -> GridSpec:
    """The ``[grid]`` table shared by fleet configs and scenarios."""
    g = t.table("grid", required=True)
    origin = g.list("origin")
    if len(origin) != 2 or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in origin):
        raise g.error("origin", f"expected [lat, lon] in degrees, got {origin!r}")
    lat, lon = float(origin[0]), float(origin[1])
    if not (-85.0 <= lat <= 85.0 and -180.0 <= lon <= 180.0):
        raise g.error("origin", f"latitude must be within +-85 and longitude +-180, got {origin!r}")
    return GridSpec(
        rows=g.int("rows", lo=2, hi=4096),
        cols=g.int("cols", lo=2, hi=4096),
        cell_m=g.float("cell_m", 1.0, lo=0.05, hi=1000.0),
        origin_lat=lat,
        origin_lon=lon,
        depth_m=g.float("depth_m", 2.0, lo=0.0, hi=11000.0),
    )


# --------------------------------------------------------------------------
# Planner parameters (shared by `shoal plan`, the fleet config and the benchmark)
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class PlannerConfig:
    """Parameters of the adaptive ACO (defaults: the paper's experiment)."""

    algorithm: str = "aco"  # "aco" or "astar"
    ants: int = 50
    iterations: int = 100
    alpha: float = 1.0
    beta: float = 5.0
    rho: float = 0.5
    rho_min: float = 0.1
    q: float = 1.0
    stall: int = 1
    patience: int = 0  # stop once the best has not improved for this many cycles (0: run them all)
    adaptive: bool = True
    connectivity: int = 8
    heuristic: str = "progress"
    seed: int | None = None

    def kwargs(self) -> dict:
        """Keyword arguments for `companion.planner.plan_path`."""
        return {
            "algorithm": self.algorithm,
            "ants": self.ants,
            "iterations": self.iterations,
            "alpha": self.alpha,
            "beta": self.beta,
            "rho": self.rho,
            "rho_min": self.rho_min,
            "q": self.q,
            "stall": self.stall,
            "patience": self.patience,
            "adaptive": self.adaptive,
            "connectivity": self.connectivity,
            "heuristic": self.heuristic,
            "seed": self.seed,
        }


def parse_planner(t: Table) -> PlannerConfig:
    p = t.table("planner")
    d = PlannerConfig()
    seed = p.data.get("seed")
    if seed is not None:
        seed = p.int("seed", lo=0)
    return PlannerConfig(
        algorithm=p.str("algorithm", d.algorithm, choices={"aco", "astar"}),
        ants=p.int("ants", d.ants, lo=1, hi=10_000),
        iterations=p.int("iterations", d.iterations, lo=1, hi=100_000),
        alpha=p.float("alpha", d.alpha, lo=0.0, hi=20.0),
        beta=p.float("beta", d.beta, lo=0.0, hi=20.0),
        rho=p.float("rho", d.rho, lo=0.0, hi=0.999),
        rho_min=p.float("rho_min", d.rho_min, lo=0.0, hi=0.999),
        q=p.float("q", d.q, lo=1e-9),
        stall=p.int("stall", d.stall, lo=1),
        patience=p.int("patience", d.patience, lo=0, hi=100_000),
        adaptive=p.bool("adaptive", d.adaptive),
        connectivity=_connectivity(p, d.connectivity),
        heuristic=p.str("heuristic", d.heuristic, choices={"progress", "goal", "euclid", "paper"}),
        seed=seed,
    )



def _connectivity(p: Table, default: int) -> int:
    value = p.int("connectivity", default)
    if value not in (4, 8):
        raise p.error("connectivity", f"expected 4 or 8, got {value}")
    return value


# --------------------------------------------------------------------------
# The companion's fleet config (config/fleet.toml)
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class FishConfig:
    """One vehicle the companion serves."""

    id: int
    connection: str
    goal: Cell
    priority: int
    speed_mps: float
    signing_key: bytes | None = None


@dataclass(frozen=True)
class ZenohConfig:
    mode: str = "peer"
    listen: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    connect: tuple[str, ...] = ()
    config_file: Path | None = None
    fleet_key: bytes | None = None
    plan_encoding: str = "json"  # "compact": plans and poses also in the compact form (companion.compact)


@dataclass(frozen=True)
class CompanionConfig:
    """Behaviour of the per-fish loop; times in seconds, distances in metres."""

    arm: bool = True
    safety_margin_s: float = 3.0
    replan_debounce_s: float = 0.1
    off_path_margin_m: float = 1.5
    obstacle_near_path_cells: int = 0
    position_timeout_s: float = 60.0  # a position still invalid this long is reported (and waited for)
    release_after_s: float = 30.0
    max_replans_per_min: int = 30
    fence_poll_s: float = 10.0  # the vehicle's geofence is downloaded again this often (0: only on changes)
    auto_timeout_s: float = 60.0  # AUTO asked for this long before the start counts as failed (and is reported)
    bus_timeout_s: float = 3.0  # no other fish heard on the bus this long: the bus is lost (`companion.busloss`)


@dataclass(frozen=True)
class FleetConfig:
    source: str
    fleet: str
    grid: GridSpec
    chart: Path | None
    planner: PlannerConfig
    companion: CompanionConfig
    zenoh: ZenohConfig
    fish: tuple[FishConfig, ...]

    def chart_grid(self):
        """The chart's blocked cells on the grid (`companion.charts.load_chart`), None without a chart."""
        from companion.charts import load_chart

        return load_chart(self.chart, self.grid) if self.chart is not None else None

    def select(self, ids) -> FleetConfig:
        """The same config restricted to the given fish ids (``--fish``)."""
        ids = set(ids)
        unknown = ids - {f.id for f in self.fish}
        if unknown:
            raise ConfigError(f"{self.source}: --fish {sorted(unknown)}: no such fish in the config")
        return FleetConfig(self.source, self.fleet, self.grid, self.chart, self.planner,
                           self.companion, self.zenoh, tuple(f for f in self.fish if f.id in ids))


def load_fleet(path) -> FleetConfig:
    """Load and validate a fleet config; every problem is a `ConfigError` naming file and field."""
    t = load_toml(path)
    fleet = t.str("fleet", "shoal")
    if not fleet or any(ch in fleet for ch in "/*?$# "):
        raise t.error("fleet", f"must be a non-empty name without '/', '*', '?', '$', '#' or spaces, got {fleet!r}")
    grid = parse_grid(t)
    chart = t.table("grid").path("chart", None)
    if chart is not None:
        _check_chart(t.table("grid"), chart, grid)
    fish = _parse_fish(t, grid)
    return FleetConfig(
        source=t.source,
        fleet=fleet,
        grid=grid,
        chart=chart,
        planner=parse_planner(t),
        companion=_parse_companion(t),
        zenoh=_parse_zenoh(t),
        fish=fish,
    )


def _parse_companion(t: Table) -> CompanionConfig:
    c = t.table("companion")
    d = CompanionConfig()
    return CompanionConfig(
        arm=c.bool("arm", d.arm),
        safety_margin_s=c.float("safety_margin_s", d.safety_margin_s, lo=0.0, hi=600.0),
        replan_debounce_s=c.float("replan_debounce_s", d.replan_debounce_s, lo=0.0, hi=60.0),
        off_path_margin_m=c.float("off_path_margin_m", d.off_path_margin_m, lo=0.1),
        obstacle_near_path_cells=c.int("obstacle_near_path_cells", d.obstacle_near_path_cells, lo=0, hi=10),
        position_timeout_s=c.float("position_timeout_s", d.position_timeout_s, lo=1.0),
        release_after_s=c.float("release_after_s", d.release_after_s, lo=0.0),
        max_replans_per_min=c.int("max_replans_per_min", d.max_replans_per_min, lo=1),
        fence_poll_s=c.float("fence_poll_s", d.fence_poll_s, lo=0.0),
        auto_timeout_s=c.float("auto_timeout_s", d.auto_timeout_s, lo=1.0, hi=3600.0),
        bus_timeout_s=c.float("bus_timeout_s", d.bus_timeout_s, lo=0.5, hi=600.0),
    )


def _parse_zenoh(t: Table) -> ZenohConfig:
    z = t.table("zenoh")
    d = ZenohConfig()
    listen = tuple(_endpoints(z, "listen", list(d.listen)))
    connect = tuple(_endpoints(z, "connect", []))
    mode = z.str("mode", d.mode, choices={"peer", "client", "router"})
    config_file = z.path("config_file", None)
    if mode == "client" and not connect and config_file is None:
        # a client talks to routers only: with none to connect to, the companion would wait for ever
        raise z.error("connect", "client mode needs at least one router endpoint, e.g. ['tcp/192.168.2.1:7447']")
    return ZenohConfig(
        mode=mode,
        listen=listen,
        connect=connect,
        config_file=config_file,
        fleet_key=read_key(z, "fleet_key", min_len=16),
        plan_encoding=z.str("plan_encoding", d.plan_encoding, choices={"json", "compact"}),
    )


def _endpoints(z: Table, key: str, default: list) -> list[str]:
    value = z.list(key, default)
    for i, ep in enumerate(value):
        if not isinstance(ep, str) or "/" not in ep:
            raise z.error(f"{key}[{i}]", f"expected an endpoint like 'tcp/127.0.0.1:7447', got {ep!r}")
    return value


def _parse_fish(t: Table, grid: GridSpec) -> tuple[FishConfig, ...]:
    tables = t.tables("fish")
    if not tables:
        raise t.error("fish", "at least one [[fish]] is required")
    out: list[FishConfig] = []
    for f in tables:
        fid = f.int("id", lo=1, hi=255)
        if any(o.id == fid for o in out):
            raise f.error("id", f"fish id {fid} appears twice")
        out.append(FishConfig(
            id=fid,
            connection=f.str("connection"),
            goal=_parse_goal(f, grid),
            priority=f.int("priority", fid),
            speed_mps=f.float("speed_mps", 0.8, lo=0.01, hi=20.0),
            signing_key=read_key(f, "signing_key", exact_len=32),
        ))
    return tuple(out)


def _parse_goal(f: Table, grid: GridSpec) -> Cell:
    """``goal = [row, col]``, or ``goal_latlon = [lat, lon]`` converted to the cell that holds it."""
    if f.has("goal_latlon"):
        ll = f.list("goal_latlon")
        if len(ll) not in (2, 3) or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in ll):
            raise f.error("goal_latlon", f"expected [lat, lon] or [lat, lon, depth], got {ll!r}")
        cell = grid.latlon_to_cell(float(ll[0]), float(ll[1]))
        if not grid.contains(cell):
            raise f.error("goal_latlon", f"{ll!r} lies off the grid (cell {list(cell)})")
        return cell
    return f.cell("goal", grid)


def read_key(t: Table, key: str, exact_len: int | None = None, min_len: int = 1) -> bytes | None:
    """A secret key named by ``<key>_file = PATH`` (hex, mode 0600 or stricter) or ``<key>_env = NAME``.

    Keys never sit in the config itself, so the config can be shared.
    """
    file_key, env_key = f"{key}_file", f"{key}_env"
    if t.has(file_key):
        p = t.path(file_key)
        mode = p.stat().st_mode & 0o777
        if mode & 0o077:
            raise t.error(file_key, f"key file {str(p)!r} has mode {oct(mode)}; it must not be readable by group or others (chmod 600)")
        text, where = p.read_text(encoding="utf-8", errors="replace").strip(), file_key
    elif t.has(env_key):
        name = t.str(env_key)
        if name not in os.environ:
            raise t.error(env_key, f"environment variable {name!r} is not set")
        text, where = os.environ[name].strip(), env_key
    else:
        return None
    try:
        value = bytes.fromhex(text)
    except ValueError:
        raise t.error(where, "key must be hexadecimal") from None
    if exact_len is not None and len(value) != exact_len:
        raise t.error(where, f"key must be {exact_len} bytes ({2 * exact_len} hex digits), got {len(value)} bytes")
    if len(value) < min_len:
        raise t.error(where, f"key must be at least {min_len} bytes, got {len(value)}")
    return value


def _check_chart(g: Table, chart: Path, grid: GridSpec) -> None:
    """The chart must be a readable map of exactly the grid's size, or a readable area file."""
    from companion.charts import load_chart
    from companion.grid import MapFormatError

    try:
        load_chart(chart, grid)
    except MapFormatError as exc:  # ChartError too
        raise g.error("chart", str(exc)) from None
