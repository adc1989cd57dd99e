"""A seeded corpus of hostile payloads on a fleet's keys, each of which a companion must reject and count.

Kinds, in turn (`KINDS`): bytes that are not JSON; JSON of the wrong schema;
a plan of a real fish with a forged HMAC tag; a validly tagged plan of a fish
id the fleet does not have; a plan with 5,000 cells (over the cell limit and
the size limit); a pose of a fish that does not exist; an obstacles report of
a real fish with cells off the grid. Payload ``i`` is `hostile` ``(i)``:
built when asked, so 100,000 of them need no memory.
"""

from __future__ import annotations

import json
import random

from companion import bus

KINDS = ("not_json", "wrong_schema", "forged_tag", "unknown_fish", "huge", "unknown_pose", "off_grid")
UNKNOWN_FISH = 200
FORGED_SEQ = 10**15  # above any real seq: a forged plan that got in would be the one planned round


def plan_dict(fleet: str, fish: int, cells: list[list[int]]) -> dict:
    return {"schema": bus.SCHEMA_PLAN, "fleet": fleet, "fish": fish, "seq": FORGED_SEQ, "stamp": 0.0,
            "status": "reached", "start": cells[0], "goal": cells[-1], "cells": cells,
            "times": [0.0] * len(cells), "waypoints": [], "length_m": 0.0, "planner": {}}


class Corpus:
    """``hostile(i)``: the key and bytes of the i-th hostile payload on ``fleet``'s keys."""

    def __init__(self, fleet: str, fleet_key: bytes, fish_ids: list[int], rows: int, cols: int, seed: int = 0):
        self.fleet, self.key, self.ids = fleet, fleet_key, fish_ids
        self.rng = random.Random(seed)
        middle = [[rows // 2, cols // 2]]
        self._huge = bus.encode(bus.sign(plan_dict(fleet, fish_ids[0], [[r % rows, r % cols] for r in range(5000)]),
                                         fleet_key))
        self._unknown = bus.encode(bus.sign(plan_dict(fleet, UNKNOWN_FISH, middle), fleet_key))
        self._unknown_pose = bus.encode({"schema": bus.SCHEMA_POSE, "fleet": fleet, "fish": UNKNOWN_FISH,
                                         "stamp": 0.0, "lat": 33.8, "lon": -118.39, "row": 1, "col": 1})
        self._off_grid = [rows + 5, 0]
        self._middle = middle

    def hostile(self, i: int) -> tuple[str, bytes]:
        kind = KINDS[i % len(KINDS)]
        fish = self.ids[i % len(self.ids)]
        k = lambda topic, f=fish: bus.key(self.fleet, f, topic)  # noqa: E731
        if kind == "not_json":
            topic = ("plan", "pose", "obstacles")[i % 3]
            return k(topic), bytes(self.rng.getrandbits(8) for _ in range(1 + i % 40)) + b"\xff{"
        if kind == "wrong_schema":
            return k("plan"), json.dumps({"schema": "shoal.plan/9", "fleet": self.fleet, "fish": fish}).encode()
        if kind == "forged_tag":
            d = plan_dict(self.fleet, fish, self._middle)
            d["tag"] = f"{self.rng.getrandbits(256):064x}"
            return k("plan"), bus.encode(d)
        if kind == "unknown_fish":
            return k("plan", UNKNOWN_FISH), self._unknown
        if kind == "huge":
            return k("plan", self.ids[0]), self._huge
        if kind == "unknown_pose":
            return k("pose", UNKNOWN_FISH), self._unknown_pose
        return k("obstacles"), bus.encode(bus.obstacles_payload(self.fleet, fish, 0.0, [self._off_grid], []))


def main(argv: list[str] | None = None) -> int:
    """The flooder as a process of its own (so that the test's recorder does not slow it down): waits to
    see a fish's liveliness token, publishes the corpus with blocking congestion control (none dropped on the
    way), prints ``flood sent N``, and keeps its session open until it is stopped (closing it at once
    would drop what is still queued)."""
    import argparse
    import signal
    import threading

    import zenoh

    ap = argparse.ArgumentParser()
    ap.add_argument("--connect", required=True)
    ap.add_argument("--fleet", required=True)
    ap.add_argument("--key", required=True, help="the fleet key, hex")
    ap.add_argument("--fish", type=int, nargs="+", required=True)
    ap.add_argument("--grid", type=int, nargs=2, required=True, metavar=("ROWS", "COLS"))
    ap.add_argument("-n", type=int, required=True)
    args = ap.parse_args(argv)
    corpus = Corpus(args.fleet, bytes.fromhex(args.key), args.fish, *args.grid, seed=16)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    conf = bus.zenoh_config("peer", (), [args.connect])
    conf.insert_json5("listen/endpoints", "[]")
    with zenoh.open(conf) as session:
        heard = threading.Event()
        # the callback only sets an event (zenoh-python: no blocking, no API calls in callbacks)
        sub = session.liveliness().declare_subscriber(f"shoal/{args.fleet}/fish/*/alive", lambda s: heard.set(),
                                                      history=True)
        # a token seen: the session with the companion is up and its declarations are known here
        if not heard.wait(30.0):
            print("flood: no fish of the fleet seen", flush=True)
            return 1
        sub.undeclare()
        print("flood: started", flush=True)
        pubs = {}
        for i in range(args.n):
            k, payload = corpus.hostile(i)
            if k not in pubs:
                pubs[k] = session.declare_publisher(k, congestion_control=zenoh.CongestionControl.BLOCK)
            pubs[k].put(payload)
        print(f"flood sent {args.n}", flush=True)
        stop.wait()
        for p in pubs.values():
            p.undeclare()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
