"""The water: the fleet of vehicles, moving obstacles, collisions and the ground-truth record.

`World.step` advances every fish by one physics step, moves the moving
obstacles, detects collisions and queues each fish's telemetry (its sonar sees
static, uncharted and moving obstacles and the other fish's cells).

A collision is a fish centre inside a blocked cell (charted or
uncharted) or a moving obstacle's cell, or two fish centres closer than half a
cell. Each is counted once, when it starts: a fish that stays in (or slides
along) obstacle cells has one collision until it is out again. The total counts
events, so two fish touching is one collision in ``collisions`` and one in each
fish's own count. The colliding fish sends STATUSTEXT (severity WARNING).
"""

from __future__ import annotations

import json
import logging
import math
import time
from pathlib import Path

import numpy as np

from companion.mavlink import mavlink
from sitl.scenario import MovingObstacle, Scenario
from sitl.vehicle import Vehicle

log = logging.getLogger(__name__)

LOG_FLUSH_S = 0.5  # wall seconds between flushes of the ground-truth log


class MovingObstacleTrack:
    """A moving obstacle's position: a closed loop through its cell centres at constant speed.

    >>> t = MovingObstacleTrack(MovingObstacle(cells=((0, 0), (0, 2)), speed_mps=1.0), cell_m=1.0)
    >>> t.position_rc(0.0), t.position_rc(1.0), t.position_rc(3.0), t.cell(1.6)
    ((0.5, 0.5), (0.5, 1.5), (0.5, 1.5), (0, 2))
    """

    def __init__(self, cfg: MovingObstacle, cell_m: float):
        self.points = [(r + 0.5, c + 0.5) for r, c in cfg.cells]
        loop = self.points + self.points[:1]
        self.legs = [(a, b, math.dist(a, b)) for a, b in zip(loop, loop[1:])]
        self.perimeter = sum(length for _, _, length in self.legs)
        self.speed_cells = cfg.speed_mps / cell_m

    def position_rc(self, t_s: float) -> tuple[float, float]:
        if self.perimeter <= 0 or self.speed_cells <= 0:
            return self.points[0]
        s = (t_s * self.speed_cells) % self.perimeter
        for a, b, length in self.legs:
            if s <= length and length > 0:
                f = s / length
                return a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1])
            s -= length
        return self.points[0]

    def cell(self, t_s: float) -> tuple[int, int]:
        r, c = self.position_rc(t_s)
        return math.floor(r), math.floor(c)


class World:
    """Every fish and obstacle of one scenario, stepped together in sim time."""

    def __init__(self, scenario: Scenario, unix_start_s: float):
        self.scenario = scenario
        self.grid = scenario.grid
        self.blocked = scenario.blocked
        self.t_s = 0.0
        self.unix_start_s = unix_start_s  # the fleet clock (SYSTEM_TIME) at sim time 0
        self.steps = 0
        self.vehicles = {f.id: Vehicle(f, scenario, unix_start_s) for f in scenario.fish}
        self.tracks = [MovingObstacleTrack(m, self.grid.cell_m) for m in scenario.moving]
        self.contacts: dict[int, set[tuple]] = {fid: set() for fid in self.vehicles}
        self.collisions = 0
        self.fish_collisions = {fid: 0 for fid in self.vehicles}
        self.events: list[dict] = []

    def step(self, dt: float) -> None:
        """Advance everything by ``dt`` sim seconds and queue the telemetry that is due."""
        self.steps += 1
        self.t_s = self.steps * dt  # not a running sum: sim time stays on the step grid
        for v in self.vehicles.values():
            v.step(dt, self.t_s)
        moving = self.moving_cells()
        for v in self.vehicles.values():
            self._check_contacts(v, moving)
        for v in self.vehicles.values():
            v.telemetry(lambda v=v: self.sonar_view(v.id, moving))
            self.events.extend(v.events)
            v.events.clear()

    def moving_cells(self) -> list[tuple[int, int]]:
        return [t.cell(self.t_s) for t in self.tracks]

    def sonar_view(self, fish_id: int, moving: list[tuple[int, int]]) -> np.ndarray:
        """What fish ``fish_id``'s sonar can hit: obstacles, moving obstacles and the other fish's cells."""
        view = self.blocked.copy()
        others = [v.cell for fid, v in self.vehicles.items() if fid != fish_id]
        for r, c in moving + others:
            if self.grid.contains((r, c)):
                view[r, c] = True
        return view

    # ------------------------------------------------------------------
    # Collisions
    # ------------------------------------------------------------------

    def _check_contacts(self, v: Vehicle, moving: list[tuple[int, int]]) -> None:
        now = self._contacts_of(v, moving)
        for key in sorted(now - self.contacts[v.id], key=str):
            self._collision(v, key)
        self.contacts[v.id] = now

    def _contacts_of(self, v: Vehicle, moving: list[tuple[int, int]]) -> set[tuple]:
        cell = v.cell
        found: set[tuple] = set()
        if self.grid.contains(cell) and self.blocked[cell]:
            found.add(("obstacle",))
        found.update(("moving", i) for i, m in enumerate(moving) if m == cell)
        half = 0.5 * self.grid.cell_m
        for fid, other in self.vehicles.items():
            if fid != v.id and math.hypot(v.pose.north_m - other.pose.north_m, v.pose.east_m - other.pose.east_m) < half:
                found.add(("fish", fid))
        return found

    def _collision(self, v: Vehicle, key: tuple) -> None:
        cell = v.cell
        if key[0] == "obstacle":
            kind = "uncharted" if self.scenario.uncharted[cell] else "static"
            detail = {"kind": kind}
        elif key[0] == "moving":
            detail = {"kind": "moving", "obstacle": key[1]}
        else:
            detail = {"kind": "fish", "other": key[1]}
        if key[0] != "fish" or v.id < key[1]:
            self.collisions += 1
        self.fish_collisions[v.id] += 1
        log.warning("fish %d: collision with %s at %s", v.id, detail, cell)
        v.statustext(f"Collision: {detail['kind']} at {cell[0]},{cell[1]}", mavlink.MAV_SEVERITY_WARNING)
        v.event("collision", cell=list(cell), **detail)

    # ------------------------------------------------------------------
    # Ground truth
    # ------------------------------------------------------------------

    def truth(self) -> list[dict]:
        """One ground-truth record per fish, as the ``--log`` file carries it; log readers depend on these keys."""
        out = []
        for v in self.vehicles.values():
            lat, lon = v.latlon
            r, c = v.cell
            out.append({
                "t": round(self.t_s, 3), "fish": v.id,
                "north": round(v.pose.north_m, 3), "east": round(v.pose.east_m, 3), "depth": round(v.pose.depth_m, 3),
                "row": r, "col": c, "lat": round(lat, 8), "lon": round(lon, 8),
                "heading": round(v.pose.heading_deg, 2),
            })
        return out

    def summary(self) -> dict:
        """The ``--summary`` object; the benchmarks and tests that read it depend on these keys."""
        return {
            "sim_time_s": round(self.t_s, 3),
            "unix_start_s": round(self.unix_start_s, 3),
            "collisions": self.collisions,
            "fish": {
                str(fid): {
                    "final_cell": list(v.cell),
                    "distance_m": round(v.distance_m, 3),
                    "items_reached": v.items_reached,
                    "collisions": self.fish_collisions[fid],
                }
                for fid, v in self.vehicles.items()
            },
        }


class TruthLog:
    """The ``--log`` JSON-lines file (fish records at ``log_hz`` sim, events as they happen, flushed often)
    and the ``--mcap`` file (`sitl.recording.McapTruth`): either, both or neither."""

    def __init__(self, path: Path | None, log_hz: float, mcap=None):
        self.file = path.open("w", encoding="utf-8") if path is not None else None
        self.mcap = mcap
        self.interval_s = 1.0 / log_hz
        self.next_s = 0.0
        self.last_flush = time.monotonic()

    def record(self, world: World) -> None:
        if self.file is None and self.mcap is None:
            world.events.clear()
            return
        for ev in world.events:
            self._write(ev)
            if self.mcap is not None:
                self.mcap.event(ev)
        flush_now = bool(world.events)
        world.events.clear()
        if world.t_s + 1e-9 >= self.next_s:
            self.next_s += self.interval_s
            for rec in world.truth():
                self._write(rec)
                if self.mcap is not None:
                    self.mcap.pose(rec)
        if flush_now or time.monotonic() - self.last_flush >= LOG_FLUSH_S:
            self.flush()

    def _write(self, obj: dict) -> None:
        if self.file is not None:
            self.file.write(json.dumps(obj, separators=(",", ":")) + "\n")

    def flush(self) -> None:
        if self.file is not None:
            self.file.flush()
            self.last_flush = time.monotonic()

    def close(self) -> None:
        if self.file is not None:
            self.file.close()
            self.file = None
        if self.mcap is not None:
            self.mcap.close()
            self.mcap = None
