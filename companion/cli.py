"""The `shoal` command: one subcommand per part, each owned by its module's ``main(argv)``."""

from __future__ import annotations

import importlib
import sys

# subcommand -> (module with main(argv), one-line help)
COMMANDS = {
    "plan": ("companion.plan_cmd", "plan one path on a map file (adaptive ACO or A*)"),
    "bench": ("companion.bench.suite", "benchmark the planner against the exact optimum and the paper"),
    "sitl": ("sitl.__main__", "run the fish emulator (MAVLink vehicles like ArduSub SITL)"),
    "companion": ("companion.daemon", "run the companion daemon for the fleet or some fish"),
    "monitor": ("companion.monitor", "watch the fleet's plans over Zenoh"),
    "router": ("companion.router", "run a Zenoh router for companions on many machines"),
    "demo": ("companion.demo", "emulator + companion + monitor on the paper's map, end to end"),
}

USAGE = "usage: shoal {" + ",".join(COMMANDS) + "} [options]   (shoal COMMAND --help for more)"


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(USAGE)
        for name, (_, text) in COMMANDS.items():
            print(f"  {name:<10} {text}")
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"shoal: unknown command {name!r}\n{USAGE}", file=sys.stderr)
        return 2
    module = importlib.import_module(COMMANDS[name][0])
    return module.main(rest)


if __name__ == "__main__":
    sys.exit(main())
