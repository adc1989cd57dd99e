"""``python -m sitl`` / ``shoal sitl``: run the fish emulator for a scenario.

Exit codes: 0 after a clean stop (SIGINT/SIGTERM), 1 if a port cannot be
opened, 2 for a bad scenario or bad arguments (one line on stderr naming the
file and field, no traceback).
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
from pathlib import Path

from companion.config import ConfigError
from sitl.scenario import load_scenario

log = logging.getLogger("sitl")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="shoal sitl", description="Emulate a fleet of ArduSub fish over MAVLink/TCP.")
    p.add_argument("--scenario", required=True, type=Path, help="scenario TOML file (config/scenarios/*.toml)")
    p.add_argument("--speedup", type=float, default=1.0, help="sim seconds per wall second (default 1)")
    p.add_argument("--log", type=Path, help="write ground truth as JSON lines to this file")
    p.add_argument("--summary", type=Path, help="write the run summary (JSON) to this file at exit")
    p.add_argument("--mcap", type=Path, help="record ground truth (poses, collisions) to this MCAP file")
    p.add_argument("--base-port", type=int, default=5760, help="TCP port of fish 1; fish i on base + 10*(i-1)")
    p.add_argument("-v", "--verbose", action="count", default=0, help="more logging (-v info, -vv debug)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    level = (logging.WARNING, logging.INFO, logging.DEBUG)[min(args.verbose, 2)]
    logging.basicConfig(level=level, format="%(asctime)s %(name)s %(levelname)s %(message)s", stream=sys.stderr)
    if not 0 < args.speedup <= 1000:
        print(f"shoal sitl: error: --speedup must be in (0, 1000], got {args.speedup}", file=sys.stderr)
        return 2
    if not 1 <= args.base_port <= 65535:
        print(f"shoal sitl: error: --base-port must be a TCP port, got {args.base_port}", file=sys.stderr)
        return 2
    try:
        scenario = load_scenario(args.scenario)
    except ConfigError as exc:
        print(f"shoal sitl: error: {exc}", file=sys.stderr)
        return 2
    from sitl.server import Server  # imported after the scenario check: a bad file fails fast

    try:
        server = Server(scenario, args.speedup, args.base_port, args.log, args.summary, args.mcap)
        ready_line = server.open()
    except (OSError, RuntimeError) as exc:  # a port in use; an MCAP file that cannot be created
        print(f"shoal sitl: error: {exc}", file=sys.stderr)
        return 1

    def stop(signum, frame) -> None:
        log.info("signal %d: stopping", signum)
        server.stopping = True

    signal.signal(signal.SIGINT, stop)
    signal.signal(signal.SIGTERM, stop)
    print(ready_line, flush=True)
    server.run()
    return 0


if __name__ == "__main__":
    sys.exit(main())
