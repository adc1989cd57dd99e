"""`shoal monitor`: watch the fleet over Zenoh.

Queries the current plans first (a late joiner sees the fleet at once), then
follows ``shoal/<fleet>/**``: a live table (fish, status, plan seq, length,
ETA, position, last update age, link), optionally a character map of the
grid with every fish's path, ``--json`` for scripts (one line per message),
``--png FILE`` for a snapshot on exit. Malformed payloads are counted and
shown, never fatal.
"""

from __future__ import annotations

import argparse
import json
import logging
import queue
import signal
import sys
import threading
import time
from dataclasses import dataclass, field

import zenoh

from companion import bus as busmod
from companion.config import ConfigError, load_fleet
from companion.missionfile import export_plans

log = logging.getLogger(__name__)

REFRESH_S = 1.0


@dataclass
class FishView:
    fish: int
    plan: dict | None = None
    pose: dict | None = None
    status: dict | None = None
    alive: bool | None = None
    updated: float = field(default_factory=time.monotonic)


class FleetView:
    """What the monitor has heard, per fish; fed from the bus inbox on the main thread."""

    def __init__(self) -> None:
        self.fish: dict[int, FishView] = {}
        self.obstacles: set[tuple[int, int]] = set()
        self.messages = 0

    def apply(self, msg: busmod.Message) -> None:
        self.messages += 1
        v = self.fish.setdefault(msg.fish, FishView(msg.fish))
        v.updated = time.monotonic()
        if msg.topic == "alive":
            v.alive = msg.data["alive"]
        elif msg.topic == "plan":
            if v.plan is None or msg.data["seq"] >= v.plan["seq"]:
                v.plan = msg.data
        elif msg.topic == "pose":
            v.pose = msg.data
        elif msg.topic == "status":
            v.status = msg.data
        elif msg.topic == "obstacles":
            self.obstacles.update(map(tuple, msg.data.get("cells", [])))
            self.obstacles.difference_update(map(tuple, msg.data.get("cleared", [])))

    def table(self, rejected: dict[str, int]) -> str:
        head = f"{'fish':>4} {'status':<17} {'seq':>4} {'length':>8} {'eta':>7} {'cell':>9} {'age':>6} {'rejected':>8} link"
        lines = [head]
        for fid in sorted(self.fish):
            v = self.fish[fid]
            p, pose = v.plan or {}, v.pose or {}
            state = (v.status or {}).get("state") or p.get("status", "-")
            eta = "-"
            if p.get("times") and pose.get("stamp") is not None and p.get("status") == "planned":
                eta = f"{max(0.0, p['times'][-1] - pose['stamp']):.0f}s"
            cell = f"{pose['row']},{pose['col']}" if pose else "-"
            link = pose.get("link", "-") if v.alive is not False else "gone"
            length = f"{p['length_m']:.1f}m" if "length_m" in p else "-"
            lines.append(f"{fid:>4} {state:<17} {str(p.get('seq', '-'))[-4:]:>4} {length:>8} {eta:>7} {cell:>9} "
                         f"{time.monotonic() - v.updated:>5.1f}s {_rejected(v.status):>8} {link}")
        bad = sum(rejected.values())
        lines.append(f"messages {self.messages}, malformed {bad}" + (f" {rejected}" if bad else ""))
        return "\n".join(lines)

    def char_map(self, rows: int, cols: int, chart=None) -> str:
        g = [["#" if chart is not None and chart[r][c] else "." for c in range(cols)] for r in range(rows)]
        for r, c in self.obstacles:
            if 0 <= r < rows and 0 <= c < cols:
                g[r][c] = "x"
        for fid, v in sorted(self.fish.items()):
            mark = str(fid % 10)
            for r, c in (v.plan or {}).get("cells", []):
                if 0 <= r < rows and 0 <= c < cols and g[r][c] == ".":
                    g[r][c] = "+"
            if v.pose:
                r, c = v.pose["row"], v.pose["col"]
                if 0 <= r < rows and 0 <= c < cols:
                    g[r][c] = mark
        return "\n".join("".join(row) for row in g)


def _rejected(status: dict | None) -> str:
    """MAVLink input the fish's companion refused: bad bytes, foreign system ids, impossible values, bad sonar."""
    if not status:
        return "-"
    link = status.get("link") or {}
    n = sum(int(link.get(k, 0)) for k in ("bad_data", "foreign_system", "bad_values"))
    return str(n + int(status.get("sonar_rejected", 0)))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="shoal monitor", description="Watch the fleet's plans over Zenoh.")
    ap.add_argument("--config", help="fleet config: fleet name, grid and Zenoh endpoint")
    ap.add_argument("--connect", help="Zenoh endpoint of a companion, e.g. tcp/127.0.0.1:7447")
    ap.add_argument("--fleet", help="fleet name (default: from --config, else 'demo')")
    ap.add_argument("--json", action="store_true", help="print one JSON line per message")
    ap.add_argument("--map", action="store_true", help="draw a character map of the grid")
    ap.add_argument("--png", help="write a snapshot image on exit")
    ap.add_argument("--export", metavar="DIR",
                    help="write each fish's current plan as DIR/fish-<id>.plan (QGroundControl) and .waypoints (MAVProxy)")
    ap.add_argument("--duration", type=float, help="stop after this many seconds")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(message)s", stream=sys.stderr)
    try:
        cfg = load_fleet(args.config) if args.config else None
    except ConfigError as exc:
        print(f"shoal monitor: {exc}", file=sys.stderr)
        return 2
    fleet = args.fleet or (cfg.fleet if cfg else "demo")
    if args.connect:
        endpoints = [args.connect]
    elif cfg and (cfg.zenoh.listen or cfg.zenoh.connect):
        endpoints = list(cfg.zenoh.listen or cfg.zenoh.connect)
    else:
        endpoints = ["tcp/127.0.0.1:7447"]
    if cfg and cfg.zenoh.config_file:
        conf = busmod.zenoh_config(cfg.zenoh.mode, (), (), cfg.zenoh.config_file)
    else:
        conf = busmod.zenoh_config("client" if args.connect or cfg is None else "peer", (), endpoints)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    with zenoh.open(conf) as session:
        b = busmod.Bus(session, fleet, cfg.zenoh.fleet_key if cfg else None)
        return _watch(b, cfg, args, stop)


def _watch(b: busmod.Bus, cfg, args, stop: threading.Event) -> int:
    view = FleetView()
    for plan in b.query_plans():
        view.apply(busmod.Message("plan", plan["fish"], plan))
        if args.json:
            print(json.dumps({"key": busmod.key(b.fleet, plan["fish"], "plan"), "via": "query", **plan}), flush=True)
    t_end = time.monotonic() + args.duration if args.duration else None
    last_draw = 0.0
    exported: dict[int, int] = {}  # fish -> seq of the plan last written with --export
    while not stop.is_set() and (t_end is None or time.monotonic() < t_end):
        try:
            msg = b.inbox.get(timeout=0.2)
        except queue.Empty:
            msg = None
        if msg is not None:
            view.apply(msg)
            if args.json:
                print(json.dumps({"key": busmod.key(b.fleet, msg.fish, msg.topic), **(msg.data or {})}), flush=True)
        if args.export:
            export_plans({f: v.plan for f, v in view.fish.items() if v.plan}, args.export, exported)
        if not args.json and time.monotonic() - last_draw >= REFRESH_S:
            last_draw = time.monotonic()
            _draw(view, b, cfg, args.map)
    if args.png and cfg is not None:
        from companion.fleetplot import plot_fleet_snapshot

        plot_fleet_snapshot(view, cfg, args.png)
    b.close()
    return 0


def _draw(view: FleetView, b: busmod.Bus, cfg, with_map: bool) -> None:
    out = ["\x1b[H\x1b[2J" if sys.stdout.isatty() else "", f"fleet {b.fleet}", view.table(b.rejected)]
    if with_map and cfg is not None:
        out.append(view.char_map(cfg.grid.rows, cfg.grid.cols, cfg.chart_grid()))
    print("\n".join(out), flush=True)


if __name__ == "__main__":
    sys.exit(main())
