"""How many agents can read the fleet at once: `FleetState` under 64 agent threads, locked reads against lock-free.

Each of 64 threads does what a fish's agent does with the fleet as plans
arrive: for every other fish's latest plan, look it up again and ask what of
it binds this fish (`FleetState.binding`), then put its own pose and read the
others' positions. It reports agent rounds per second for `FleetState` as it
is (lock-free reads) and, in the same process as the reference, for the same
class with every read taken under its lock (how the fleet state was read
before); medians of ``--repeats`` runs of ``--seconds`` each.

    python -m companion.bench.fleetstate [--fish 64] [--seconds 2] [--repeats 3]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import threading
import time

from companion.bus import Plan
from companion.fleet import FleetState


class LockedReads(FleetState):
    """The reference: every read of the fleet waits for the lock, as writers do."""

    def latest_plan(self, fish):
        with self._lock:
            return super().latest_plan(fish)

    def _all(self):
        with self._lock:
            return super()._all()

    def respected(self, fish, plan, now_mono=None, commit_until=None):
        with self._lock:
            pass  # the lost-fish check read the peer under the lock
        return super().respected(fish, plan, now_mono, commit_until)

    def update_pose(self, pose):
        with self._lock:
            self._peer(pose["fish"]).pose = pose


def rounds_per_s(cls, fish: int, seconds: float) -> float:
    fs = cls({i: i for i in range(1, fish + 1)}, 30.0)
    cells = tuple((0, c) for c in range(40))
    times = tuple(1000.0 + 1.25 * c for c in range(40))
    for i in range(1, fish + 1):
        fs.update_plan(Plan("bench", i, 1, 1000.0, "planned", (0, 0), (0, 39), cells, times))
    stop = threading.Event()
    counts = [0] * fish

    def agent(k: int) -> None:
        me, n = k + 1, 0
        while not stop.is_set():
            for p in fs.latest_plans(me):
                if p == fs.latest_plan(p.fish):
                    fs.binding(me, None, p, 1002.5, now_mono=0.0)
            fs.update_pose({"fish": me, "row": 0, "col": 0})
            (0, 1) in fs.around_others(me)
            n += 1
        counts[k] = n

    threads = [threading.Thread(target=agent, args=(k,)) for k in range(fish)]
    t0 = time.perf_counter()
    for th in threads:
        th.start()
    time.sleep(seconds)
    stop.set()
    for th in threads:
        th.join()
    return sum(counts) / (time.perf_counter() - t0)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m companion.bench.fleetstate", description=__doc__.splitlines()[0])
    ap.add_argument("--fish", type=int, default=64)
    ap.add_argument("--seconds", type=float, default=2.0)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    if args.fish < 2 or args.seconds <= 0 or args.repeats < 1:
        ap.error("--fish >= 2, --seconds > 0 and --repeats >= 1")
    runs = {"lock-free reads": [], "locked reads (reference)": []}
    for _ in range(args.repeats):  # interleaved, so that a busy moment hits both
        runs["lock-free reads"].append(rounds_per_s(FleetState, args.fish, args.seconds))
        runs["locked reads (reference)"].append(rounds_per_s(LockedReads, args.fish, args.seconds))
    medians = {k: statistics.median(v) for k, v in runs.items()}
    for k, v in medians.items():
        print(f"{k:>26}: {v:8.0f} agent rounds/s (median of {args.repeats}; {args.fish} threads, "
              f"{args.fish - 1} plans each round)")
    print(f"{'ratio':>26}: {medians['lock-free reads'] / medians['locked reads (reference)']:.1f} x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
