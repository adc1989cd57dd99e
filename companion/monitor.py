"""`shoal monitor`: watch the fleet over Zenoh, in the terminal, in Foxglove, or into an MCAP file.

Queries the current plans first (a late joiner sees the fleet at once), then
follows ``shoal/<fleet>/**`` into a `companion.fleetview.FleetView`:

* on a terminal, a live table (rich): fish, state, plan seq, length, ETA,
  cell, age of the last update, rejected input, link; with ``--map`` a
  character map of the grid. When stdout is not a terminal, one plain line per
  fish whenever its state, plan, rejected count or link changes;
* ``--foxglove [HOST:]PORT`` serves the fleet on the Foxglove WebSocket
  protocol and ``--mcap FILE`` records the same topics (`companion.foxglove`);
  the file is finished cleanly at ``--duration``, on SIGINT and on SIGTERM;
* ``--json`` prints one line per message instead of the table;
  ``--png FILE`` writes a snapshot on exit.

Malformed payloads are counted and shown, never fatal.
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
from pathlib import Path

import zenoh
from rich.console import Console, Group
from rich.live import Live
from rich.table import Table
from rich.text import Text

from companion import bus as busmod
from companion import thinbus
from companion.config import ConfigError, load_fleet
from companion.fleetview import COLUMNS, FleetView
from companion.missionfile import export_plans

log = logging.getLogger(__name__)

REFRESH_S = 1.0
FOXGLOVE_DEFAULT = "127.0.0.1:8765"


def parse_listen(text: str) -> tuple[str, int]:
    """``[HOST:]PORT`` as ``(host, port)``; the host defaults to loopback.

    >>> parse_listen("9000"), parse_listen("0.0.0.0:8765")
    (('127.0.0.1', 9000), ('0.0.0.0', 8765))
    >>> parse_listen("host:x")
    Traceback (most recent call last):
    ...
    ValueError: --foxglove: expected [HOST:]PORT with PORT in 0..65535, got 'host:x'
    """
    host, _, port = text.rpartition(":")
    if not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"--foxglove: expected [HOST:]PORT with PORT in 0..65535, got {text!r}")
    return host or "127.0.0.1", int(port)


class Display:
    """The table (and map) on a terminal, redrawn in place; plain lines of what changed elsewhere."""

    def __init__(self, fleet: str, char_map=None, console: Console | None = None):
        self.fleet = fleet
        self.char_map = char_map  # view -> str, or None
        self.console = console or Console()
        self.live: Live | None = None
        self._shown: dict[int, tuple] = {}

    def __enter__(self) -> Display:
        if self.console.is_terminal:
            self.live = Live(console=self.console, auto_refresh=False, transient=False)
            self.live.start()
        return self

    def __exit__(self, *exc) -> None:
        if self.live is not None:
            self.live.stop()

    def draw(self, view: FleetView, malformed: dict[str, int]) -> None:
        if self.live is None:
            self._lines(view)
            return
        table = Table(title=f"fleet {self.fleet}", caption=view.footer(malformed))
        for name in COLUMNS:
            table.add_column(name, justify="left" if name in ("status", "link") else "right")
        for row in view.rows():
            table.add_row(*row, style="red" if row[1] in ("lost", "holding", "bus_lost") else None)
        parts = [table] + ([Text(self.char_map(view))] if self.char_map else [])
        self.live.update(Group(*parts), refresh=True)

    def _lines(self, view: FleetView) -> None:
        for row in view.rows():
            fields = dict(zip(COLUMNS, row))
            key = (fields["status"], fields["seq"], fields["rejected"], fields["link"])
            if self._shown.get(int(row[0])) != key:
                self._shown[int(row[0])] = key
                print(" ".join(f"{k} {v}" for k, v in fields.items() if k != "age"), flush=True)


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
    ap.add_argument("--foxglove", nargs="?", const=FOXGLOVE_DEFAULT, metavar="[HOST:]PORT",
                    help=f"serve the fleet to Foxglove over WebSocket (default {FOXGLOVE_DEFAULT})")
    ap.add_argument("--mcap", type=Path, help="record the Foxglove topics to this MCAP file")
    ap.add_argument("--duration", type=float, help="stop after this many seconds")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(message)s", stream=sys.stderr)
    try:
        cfg = load_fleet(args.config) if args.config else None
        serve = parse_listen(args.foxglove) if args.foxglove else None
    except (ConfigError, ValueError) as exc:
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
    try:
        sink = _sink(cfg, serve, args.mcap)
    except (OSError, RuntimeError) as exc:  # a port in use, a file that cannot be written
        print(f"shoal monitor: {exc}", file=sys.stderr)
        return 1
    try:
        with zenoh.open(conf) as session:
            # with the fleet's grid it also reads the compact forms (a monitor on the far side of a thin link)
            b = thinbus.ThinBus(session, fleet, cfg.grid, cfg.zenoh.fleet_key) if cfg else busmod.Bus(session, fleet)
            return _watch(b, cfg, args, stop, sink)
    finally:
        if sink is not None:
            sink.close()
            if args.mcap:
                print(f"shoal monitor: wrote {args.mcap}", file=sys.stderr, flush=True)


def _sink(cfg, serve, mcap: Path | None):
    if serve is None and mcap is None:
        return None
    from companion.foxglove import FoxgloveSink  # the SDK is loaded only when asked for

    chart = cfg.chart_grid() if cfg is not None else None
    sink = FoxgloveSink(cfg.grid if cfg else None, chart, [f.id for f in cfg.fish] if cfg else (),
                        serve=serve, mcap_path=mcap)
    if cfg is None:
        print("shoal monitor: no --config: /tf, /scene and /chart need the fleet's grid", file=sys.stderr)
    if sink.port is not None:
        print(f"shoal monitor: Foxglove live view on ws://{serve[0]}:{sink.port}", file=sys.stderr, flush=True)
    if mcap is not None:
        print(f"shoal monitor: recording to {mcap}", file=sys.stderr, flush=True)
    return sink


def _watch(b: busmod.Bus, cfg, args, stop: threading.Event, sink) -> int:
    view = FleetView()
    print(f"shoal monitor: watching fleet {b.fleet}", file=sys.stderr, flush=True)
    for plan in b.query_plans():
        _take(view, sink, busmod.Message("plan", plan["fish"], plan))
        if args.json:
            print(json.dumps({"key": busmod.key(b.fleet, plan["fish"], "plan"), "via": "query", **plan}), flush=True)
    t_end = time.monotonic() + args.duration if args.duration else None
    char_map = _char_map(cfg) if args.map and cfg is not None else None
    last_draw = 0.0
    exported: dict[int, int] = {}  # fish -> seq of the plan last written with --export
    with Display(b.fleet, char_map) as display:
        while not stop.is_set() and (t_end is None or time.monotonic() < t_end):
            try:
                msg = b.inbox.get(timeout=0.2)
            except queue.Empty:
                msg = None
            if msg is not None:
                _take(view, sink, msg)
                if args.json:
                    print(json.dumps({"key": busmod.key(b.fleet, msg.fish, msg.topic), **(msg.data or {})}), flush=True)
            if args.export:
                export_plans({f: v.plan for f, v in view.fish.items() if v.plan}, args.export, exported)
            if time.monotonic() - last_draw >= REFRESH_S:
                last_draw = time.monotonic()
                if sink is not None:
                    sink.refresh(view)
                if not args.json:
                    display.draw(view, b.rejected)
        while True:  # what arrived before the stop is recorded too
            try:
                _take(view, sink, b.inbox.get_nowait())
            except queue.Empty:
                break
        if sink is not None:
            sink.refresh(view)
    if args.png and cfg is not None:
        from companion.fleetplot import plot_fleet_snapshot

        plot_fleet_snapshot(view, cfg, args.png)
    b.close()
    return 0


def _take(view: FleetView, sink, msg: busmod.Message) -> None:
    if view.apply(msg) and sink is not None:
        sink.on_message(msg)


def _char_map(cfg):
    chart = cfg.chart_grid()
    return lambda view: view.char_map(cfg.grid.rows, cfg.grid.cols, chart)


if __name__ == "__main__":
    sys.exit(main())
