"""What the end-to-end tests share: whole-system runs on `companion.launch`, and the independent conflict check.

Runs on ephemeral ports: `run_pair` (the emulator and one companion process,
followed through the companion's output lines) and `FleetRun` (the emulator
and one or more companion processes, plus `Recorder`, a test-owned Zenoh
session that records every sample under ``shoal/<fleet>/**``). Every process
is stopped when the ``with`` block ends, passed or failed. The verdict comes
from the emulator's ``--summary`` (ground truth), not from what a companion
believes.

`independent_conflicts` checks the plans heard on the bus without calling
`companion.fleet`:

* plan ``i`` of a fish is current on the fleet clock from its ``stamp`` until
  the ``stamp`` of the fish's next plan (the last plan: forever);
* the fish occupies ``cells[k]`` over ``[times[k], times[k+1])`` and its last
  cell from ``times[-1]`` on, forever;
* margin 0 and strict overlaps (``a < d and c < b``): a hand-over at the same
  instant is not a conflict. The companions plan with a 3 s margin, so this
  is the loosest check that still defines a vertex or swap conflict; anything
  it finds is a real planned overlap, not a margin violation;
* occupancy and step intervals are clipped to the window in which both plans
  were current: a superseded plan's future is not a plan any more.
"""

from __future__ import annotations

import json
import math
import queue
import time
from contextlib import ExitStack, contextmanager
from pathlib import Path

import numpy as np
import zenoh
from procs import ROOT, free_port, free_port_base, launch

from companion.bus import zenoh_config
from companion.compact import TOPICS as COMPACT_TOPICS
from companion.grid import format_movingai
from companion.launch import Child, fleet_toml, scenario_toml

MAPS = ROOT / "config" / "maps"
PAIR_SPEEDUP = 8
FLEET_SPEEDUP = 4
ARRIVE_S = 60.0  # wall seconds for the whole fleet to arrive
INDEPENDENT_MARGIN_S = 0.0
PLANNER = "[planner]\nants = 20\niterations = 30\n"


# --------------------------------------------------------------------------
# One emulator and one companion process
# --------------------------------------------------------------------------


def pair_fleet_toml(rows: int, cols: int, fish: list[tuple[int, tuple[int, int]]], base_port: int,
                    chart: Path | None = None) -> str:
    """A fleet config for fish ``(id, goal)`` served by an emulator on ``base_port``, Zenoh on a free port."""
    return fleet_toml(f"e2e{base_port}", rows, cols, fish, base_port, f"tcp/127.0.0.1:{free_port()}", chart=chart)


@contextmanager
def run_pair(tmp_path: Path, scenario: str, fleet_of_port, speedup: float = PAIR_SPEEDUP):
    """Start the emulator, then the companion; yield (companion, summary path, emulator); always stop both."""
    base = free_port_base(3)
    (tmp_path / "scenario.toml").write_text(scenario)
    (tmp_path / "fleet.toml").write_text(fleet_of_port(base))
    summary = tmp_path / "summary.json"
    with launch() as procs:
        sitl = procs.emulator(tmp_path / "scenario.toml", speedup=speedup, base_port=base, summary=summary,
                              name="sitl")
        comp = procs.companion(tmp_path / "fleet.toml")
        yield comp, summary, sitl


def ground_truth(comp: Child, sitl: Child, summary: Path) -> dict:
    """Stop the companion, then the emulator (it writes the summary on the way out), and read it."""
    assert comp.stop() == 0, comp.output()
    assert sitl.stop() == 0, sitl.output()
    return json.loads(summary.read_text())


# --------------------------------------------------------------------------
# The independent conflict check (deliberately not companion.fleet)
# --------------------------------------------------------------------------


def _overlap(a: float, b: float, c: float, d: float) -> tuple[float, float] | None:
    lo, hi = max(a, c), min(b, d)
    return (lo, hi) if lo < hi else None


def _occupied(plan: dict) -> list[tuple[tuple[int, int], float, float]]:
    cells, times = plan["cells"], plan["times"]
    out = []
    for k, c in enumerate(cells):
        end = times[k + 1] if k + 1 < len(cells) else math.inf
        out.append(((c[0], c[1]), times[k] - INDEPENDENT_MARGIN_S, end + INDEPENDENT_MARGIN_S))
    return out


def _steps(plan: dict) -> list[tuple[tuple[int, int], tuple[int, int], float, float]]:
    cells, times = plan["cells"], plan["times"]
    return [((cells[k][0], cells[k][1]), (cells[k + 1][0], cells[k + 1][1]), times[k], times[k + 1])
            for k in range(len(cells) - 1) if cells[k] != cells[k + 1]]


def current_windows(plans: list[dict]) -> list[tuple[dict, float, float]]:
    """Each plan of one fish with the fleet-clock window in which it was that fish's current plan."""
    ordered = sorted(plans, key=lambda p: p["seq"])
    return [(p, p["stamp"], ordered[i + 1]["stamp"] if i + 1 < len(ordered) else math.inf)
            for i, p in enumerate(ordered)]


def independent_conflicts(plans: list[dict]) -> list[str]:
    """Every vertex and swap conflict between plans of different fish that were current together."""
    by_fish: dict[int, list[dict]] = {}
    for p in plans:
        by_fish.setdefault(p["fish"], []).append(p)
    windows = {f: current_windows(ps) for f, ps in by_fish.items()}
    found = []
    fish = sorted(windows)
    for i, fa in enumerate(fish):
        for fb in fish[i + 1:]:
            for pa, a0, a1 in windows[fa]:
                for pb, b0, b1 in windows[fb]:
                    w = _overlap(a0, a1, b0, b1)
                    if w is not None:
                        found.extend(pair_conflicts(pa, pb, w))
    return found


def pair_conflicts(pa: dict, pb: dict, w: tuple[float, float]) -> list[str]:
    out = []
    occ_b: dict[tuple[int, int], list[tuple[float, float]]] = {}
    for cell, lo, hi in _occupied(pb):
        if _overlap(lo, hi, *w):
            occ_b.setdefault(cell, []).append((lo, hi))
    for cell, lo, hi in _occupied(pa):
        for blo, bhi in occ_b.get(cell, ()):
            both = _overlap(lo, hi, blo, bhi)
            if both and _overlap(*both, *w):
                out.append(f"vertex: fish {pa['fish']} plan {pa['seq']} and fish {pb['fish']} plan {pb['seq']} "
                           f"both in {list(cell)} over {both}")
    for c1, c2, lo, hi in _steps(pa):
        for d1, d2, blo, bhi in _steps(pb):
            if (d1, d2) == (c2, c1):
                both = _overlap(lo, hi, blo, bhi)
                if both and _overlap(*both, *w):
                    out.append(f"swap: fish {pa['fish']} plan {pa['seq']} {list(c1)}->{list(c2)} and fish "
                               f"{pb['fish']} plan {pb['seq']} over {both}")
    return out


# --------------------------------------------------------------------------
# The fleet: the emulator, companion processes and the recording session
# --------------------------------------------------------------------------


def chart_scenario_toml(rows: int, cols: int, fish, uncharted: list[tuple[int, int]] = ()) -> str:
    """A scenario on ``chart.map`` (next to it): ``fish`` is ``[(id, start, heading_deg)]``."""
    extra = '\n[obstacles]\nmap = "chart.map"\n'
    if uncharted:
        extra += f"\n[[uncharted]]\ncells = {json.dumps([list(c) for c in uncharted])}\n"
    return scenario_toml(rows, cols, fish, extra)


class Recorder:
    """A test-owned Zenoh session on ``shoal/<fleet>/**``: every sample, parsed as JSON, in arrival order."""

    def __init__(self, fleet: str, connect: list[str], accept=None, listen: str | None = None):
        """``accept(key, payload)``: which samples to keep (default: all); those that are not JSON are
        never kept, only counted (``dropped``). ``listen``: an endpoint the companions connect to, so
        that the recorder subscribes before they start (a sample published once, such as a sonar's
        first obstacle, would otherwise be missed by a recorder that joined after it)."""
        conf = zenoh_config("peer", (), connect)
        self.accept = accept or (lambda k, d: True)
        self.dropped = 0
        conf.insert_json5("listen/endpoints", json.dumps([listen] if listen else []))
        self.fleet = fleet
        self.session = zenoh.open(conf)
        self._q: queue.Queue = queue.Queue()
        # the callback only enqueues (zenoh-python: no blocking, no API calls in callbacks)
        self._sub = self.session.declare_subscriber(
            f"shoal/{fleet}/**", lambda s: self._q.put((str(s.key_expr), s.payload.to_bytes())))
        self.samples: list[tuple[str, dict]] = []
        self.compact: list[tuple[str, bytes]] = []

    def plans(self) -> list[dict]:
        return [d for k, d in self.samples if k.endswith("/plan")]

    def latest(self) -> dict[int, dict]:
        out: dict[int, dict] = {}
        for p in self.plans():
            if p["fish"] not in out or p["seq"] > out[p["fish"]]["seq"]:
                out[p["fish"]] = p
        return out

    def drain(self, timeout_s: float = 5.0) -> None:
        """Take in every sample that has arrived so far."""
        self.wait_until(lambda r: r._q.empty(), timeout_s, "the samples so far taken in")

    def wait_until(self, done, timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                k, payload = self._q.get(timeout=0.2)
            except queue.Empty:
                k = None
            if k is not None and k.rsplit("/", 1)[-1] in COMPACT_TOPICS:
                self.compact.append((k, payload))  # binary: the tests decode them
            elif k is not None:
                try:
                    d = json.loads(payload)
                except ValueError:
                    d = None
                if isinstance(d, dict) and self.accept(k, d):
                    self.samples.append((k, d))
                else:
                    self.dropped += 1
            if done(self):
                return
        states = {f: p["status"] for f, p in self.latest().items()}
        raise AssertionError(f"{what}: not within {timeout_s} s; latest plan status per fish: {states}")

    def close(self) -> None:
        self._sub.undeclare()
        self.session.close()


def collision_events(truth_log: Path) -> list[str]:
    """The collision records of an emulator's ``--log`` (none when it wrote no log)."""
    return [ln for ln in truth_log.read_text().splitlines() if '"collision"' in ln] if truth_log.exists() else []


class FleetRun:
    """Emulator + companion process(es) for one scenario, on ephemeral ports; everything stopped on exit.

    ``groups`` splits the fish among companion processes (``--fish``); process
    k listens on its own endpoint and connects to the recorder's and to the
    endpoints of processes before it, or, with ``client_of``, is a Zenoh client
    of the router at ``client_of[k]`` (started by the caller; the recorder joins
    ``recorder_at``).
    """

    def __init__(self, tmp_path: Path, rows: int, cols: int, chart: np.ndarray, fish, groups=None,
                 uncharted=(), scenario: Path | None = None, planner: str = PLANNER, speedup: float = FLEET_SPEEDUP,
                 client_of: list[str] | None = None, recorder_at: str | None = None, accept=None):
        self.tmp = tmp_path
        self.fleet = f"e2e{free_port()}"
        self.goals = {fid: goal for fid, _, _, goal in fish}
        self.groups = groups or [sorted(self.goals)]
        self.base = free_port_base(max(self.goals) + 1)
        self.speedup = speedup
        self.client_of = client_of
        self.recorder_at = recorder_at
        self.accept = accept  # which samples the recorder keeps (`Recorder`)
        self.endpoints = [f"tcp/127.0.0.1:{free_port()}" for _ in self.groups]
        # peers: the recorder listens here, opened before the companions, which connect to it
        self.recorder_listen = None if client_of is not None else f"tcp/127.0.0.1:{free_port()}"
        (tmp_path / "chart.map").write_text(format_movingai(chart))
        if scenario is None:
            scenario = tmp_path / "scenario.toml"
            scenario.write_text(chart_scenario_toml(rows, cols, [(f, s, h) for f, s, h, _ in fish], uncharted))
        self.scenario = scenario
        self.configs = []
        for k, _ in enumerate(self.groups):
            path = tmp_path / f"fleet{k}.toml"
            connect, mode = ([self.recorder_listen, *self.endpoints[:k]], "peer") if client_of is None \
                else ([client_of[k]], "client")
            path.write_text(fleet_toml(self.fleet, rows, cols, sorted(self.goals.items()), self.base,
                                       self.endpoints[k], connect, tmp_path / "chart.map", planner, mode))
            self.configs.append(path)
        self.summary_path = tmp_path / "summary.json"
        self.stack = ExitStack()
        self.procs = launch()
        self.sitl: Child | None = None
        self.companions: list[Child] = []
        self.recorder: Recorder | None = None

    def __enter__(self) -> FleetRun:
        try:
            if self.recorder_listen is not None:
                self._open_recorder()
            self.stack.enter_context(self.procs)
            self.sitl = self.procs.emulator(self.scenario, speedup=self.speedup, base_port=self.base,
                                            summary=self.summary_path, truth_log=self.tmp / "truth.jsonl",
                                            name="sitl")
            for k, group in enumerate(self.groups):
                self.companions.append(self.procs.companion(self.configs[k], fish=self._fish(k),
                                                            name=f"companion{group}"))
            if self.recorder is None:  # clients: through their router, which is up by now
                self._open_recorder()
        except BaseException:
            self.stack.close()
            raise
        return self

    def _open_recorder(self) -> None:
        if self.recorder_listen is not None:
            self.recorder = Recorder(self.fleet, [], self.accept, listen=self.recorder_listen)
        else:
            self.recorder = Recorder(self.fleet, self.endpoints if self.recorder_at is None else [self.recorder_at], self.accept)
        self.stack.callback(self.recorder.close)

    def __exit__(self, *exc) -> None:
        self.stack.close()

    def _fish(self, k: int) -> list[int]:
        """The ``--fish`` of companion process ``k``: none when one process serves them all."""
        return self.groups[k] if len(self.groups) > 1 else []

    def output(self) -> str:
        return "\n".join(c.output() for c in self.companions)

    def restart_companion(self, k: int, name: str) -> Child:
        """Companion process ``k`` again, with the same command line, in place of the old one (stopped at exit)."""
        again = self.procs.companion(self.configs[k], fish=self._fish(k), name=name)
        self.companions[k] = again
        return again

    def wait_all_reached(self, timeout_s: float = ARRIVE_S) -> None:
        goals = self.goals
        try:
            self.recorder.wait_until(
                lambda r: all(r.latest().get(f, {}).get("status") == "reached" for f in goals), timeout_s,
                "every fish reached its goal")
        except AssertionError as exc:
            (self.tmp / "companion.log").write_text(self.output())
            keep = [ln for ln in self.output().splitlines() if "replan" in ln or "holding" in ln or "obstacle" in ln]
            raise AssertionError(f"{exc}\n(companion log in {self.tmp})\n" + "\n".join(keep[-60:])) from None

    def ground_truth(self) -> dict:
        """Stop the companions, then the emulator (it writes the summary at exit); the summary."""
        for comp in self.companions:
            assert comp.stop() == 0, comp.output()[-3000:]
        assert self.sitl.stop() == 0, self.sitl.output()
        return json.loads(self.summary_path.read_text())

    def assert_arrived_without_collisions(self, plans: list[dict] | None = None) -> None:
        """Ground truth: 0 collisions, every fish at its goal; no planned conflict between ``plans``
        (default: every plan the recorder heard)."""
        truth = self.ground_truth()
        finals = {int(f): tuple(s["final_cell"]) for f, s in truth["fish"].items()}
        events = collision_events(self.tmp / "truth.jsonl")
        assert (truth["collisions"], finals) == (0, self.goals), (truth, events)
        conflicts = independent_conflicts(self.recorder.plans() if plans is None else plans)
        assert conflicts == [], conflicts

    def shared_cells(self) -> set[tuple[int, int]]:
        """Cells that the plans of two or more fish pass: the check above had something to separate."""
        seen: dict[tuple[int, int], set[int]] = {}
        for p in self.recorder.plans():
            for c in p["cells"]:
                seen.setdefault((c[0], c[1]), set()).add(p["fish"])
        return {c for c, f in seen.items() if len(f) > 1}
