"""`shoal router`: a Zenoh router, for companions on separate vehicles.

In peer mode (the default) every companion connects to the others' listen
endpoints; across machines that is one link per pair and a config to edit on
every vehicle when one is added. With a router, each companion runs in
``client`` mode and connects to one endpoint, the router's; routers on two
gateways (one per surface buoy, say) connect to each other and forward
between their clients::

    shoal router --listen tcp/0.0.0.0:7447                                # gateway A
    shoal router --listen tcp/0.0.0.0:7447 --connect tcp/gateway-a:7447    # gateway B

It is zenoh-python's own router mode: the same Zenoh version as the
companions, nothing else to install. Multicast scouting stays off, as for
every shoal session: routers and clients find each other by endpoint only.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
from pathlib import Path

from companion import bus as busmod

log = logging.getLogger(__name__)

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="shoal router", description="Run a Zenoh router for the fleet's companions.")
    ap.add_argument("--listen", action="append", metavar="ENDPOINT",
                    help=f"endpoint to listen on, repeatable (default {DEFAULT_LISTEN})")
    ap.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                    help="another router to link to, repeatable")
    ap.add_argument("--config", type=Path, metavar="FILE",
                    help="a Zenoh JSON5 config (TLS, access control); --listen and --connect apply on top")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s", stream=sys.stdout)
    import zenoh

    listen = args.listen or [DEFAULT_LISTEN]
    if args.config is not None and not args.config.is_file():
        print(f"shoal router: --config {args.config}: no such file", file=sys.stderr)
        return 2
    try:
        conf = busmod.zenoh_config("router", listen, args.connect, args.config)
        session = zenoh.open(conf)
    except zenoh.ZError as exc:  # an endpoint zenoh cannot parse or bind, a bad config file
        print(f"shoal router: cannot open a router with listen={listen} connect={args.connect}: {exc}",
              file=sys.stderr)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    print(f"shoal-router ready listen={','.join(listen)} connect={','.join(args.connect) or '-'} "
          f"zid={session.info.zid()}", flush=True)
    try:
        stop.wait()
    finally:
        session.close()
    log.info("router stopped")
    return 0


if __name__ == "__main__":
    sys.exit(main())
