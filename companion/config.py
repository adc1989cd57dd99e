"""Typed configuration: TOML files validated once, at load, with errors that name file, field and value.

The readers here (`Table`) are shared by the companion's fleet config and the
emulator's scenario files, so both report bad input the same way::

    config/fleet.toml: grid.rows: expected a positive integer, got -3
"""

from __future__ import annotations

import math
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
