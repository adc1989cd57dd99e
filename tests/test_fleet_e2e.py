"""Fleet end to end over Zenoh: the emulator and one or three companion processes, real ports, real sessions.

Every test starts ``python -m sitl`` on an ephemeral base port and the
companion(s) with ephemeral Zenoh listen endpoints on loopback (multicast
scouting off). A test-owned Zenoh session connects to the companions'
endpoints and records every sample under ``shoal/<fleet>/**``. The verdict
comes from two independent sources:

* the emulator's ``--summary`` (ground truth): zero collisions, every fish's
  final cell is its goal;
* `independent_conflicts`, written here and not calling `companion.fleet`:
  over every plan ever published, for each pair of fish and each pair of
  plans that were current at the same time, no vertex and no swap conflict.

Conflict check used here (SPEC section 6 without the safety margin):

* plan ``i`` of a fish is current on the fleet clock from its ``stamp`` until
  the ``stamp`` of the fish's next plan (the last plan: forever);
* the fish occupies ``cells[k]`` over ``[times[k], times[k+1])`` and its last
  cell from ``times[-1]`` on, forever;
* margin 0 and strict overlaps (``a < d and c < b``): a hand-over at the same
  instant is not a conflict. The companions plan with a 3 s margin, so this
  is the loosest check that is still the SPEC definition; anything it finds
  is a real planned overlap, not a margin violation;
* occupancy and step intervals are clipped to the window in which both plans
  were current: a superseded plan's future is not a plan any more.
"""

from __future__ import annotations

import json
import math
import queue
import time
from contextlib import ExitStack
from pathlib import Path

import numpy as np
import pytest
import zenoh

from companion.bus import zenoh_config
from companion.grid import format_movingai, load_map
from procs import ROOT, Proc, free_port, free_port_base, python_module

pytestmark = pytest.mark.slow

SPEEDUP = 4
READY_S = 60.0
ARRIVE_S = 60.0  # wall seconds for the whole fleet to arrive
INDEPENDENT_MARGIN_S = 0.0
ORIGIN = "[33.8103, -118.3939]"
PLANNER = "[planner]\nants = 20\niterations = 30\n"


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
                        found.extend(_pair_conflicts(pa, pb, w))
    return found


def _pair_conflicts(pa: dict, pb: dict, w: tuple[float, float]) -> list[str]:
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


def test_independent_check_finds_a_vertex_and_a_swap_and_respects_windows():
    a = {"fish": 1, "seq": 1, "stamp": 0.0, "cells": [[0, 0], [0, 1], [0, 2]], "times": [0.0, 1.0, 2.0]}
    b = {"fish": 2, "seq": 1, "stamp": 0.0, "cells": [[0, 2], [0, 1], [5, 5]], "times": [0.0, 1.2, 1.8]}
    assert independent_conflicts([a, b]) == [
        "vertex: fish 1 plan 1 and fish 2 plan 1 both in [0, 1] over (1.2, 1.8)",
        "swap: fish 1 plan 1 [0, 1]->[0, 2] and fish 2 plan 1 over (1.0, 1.2)",
    ]
    # fish 2 replans at t=0.5, before they meet: its first plan's future is no plan any more
    b2 = {"fish": 2, "seq": 2, "stamp": 0.5, "cells": [[0, 2], [1, 2], [2, 2]], "times": [0.5, 1.5, 2.5]}
    assert independent_conflicts([a, b, b2]) == []
    # a hand-over at the same instant is no conflict (margin 0, strict overlap)
    c = {"fish": 3, "seq": 1, "stamp": 0.0, "cells": [[0, 0], [9, 9]], "times": [-5.0, 0.0]}
    assert independent_conflicts([a, c]) == []


# --------------------------------------------------------------------------
# Processes and the recording session
# --------------------------------------------------------------------------


def grid_toml(rows: int, cols: int) -> str:
    return f"[grid]\nrows = {rows}\ncols = {cols}\ncell_m = 1.0\norigin = {ORIGIN}\ndepth_m = 2.0\n"


def fleet_toml(fleet: str, rows: int, cols: int, chart: Path, fish, base_port: int, listen: str,
               connect: list[str], planner: str = PLANNER) -> str:
    """A fleet config: ``fish`` is ``[(id, goal)]``; fish i's emulator port is base + 10*(i-1)."""
    text = f'fleet = "{fleet}"\n' + grid_toml(rows, cols) + f'chart = "{chart}"\n\n' + planner
    text += f'\n[zenoh]\nmode = "peer"\nlisten = ["{listen}"]\nconnect = {json.dumps(connect)}\n'
    for fid, goal in fish:
        text += (f'\n[[fish]]\nid = {fid}\nconnection = "tcp:127.0.0.1:{base_port + 10 * (fid - 1)}"\n'
                 f'goal = [{goal[0]}, {goal[1]}]\n')
    return text


def scenario_toml(rows: int, cols: int, fish, uncharted: list[tuple[int, int]] = ()) -> str:
    """A scenario on ``chart.map`` (next to it): ``fish`` is ``[(id, start, heading_deg)]``."""
    text = grid_toml(rows, cols) + '\n[obstacles]\nmap = "chart.map"\n'
    if uncharted:
        text += f"\n[[uncharted]]\ncells = {json.dumps([list(c) for c in uncharted])}\n"
    for fid, start, heading in fish:
        text += f"\n[[fish]]\nid = {fid}\nstart = [{start[0]}, {start[1]}]\nheading_deg = {heading}\n"
    return text + "\n[sim]\nekf_origin_delay_s = 1.0\n"


class Recorder:
    """A test-owned Zenoh session on ``shoal/<fleet>/**``: every sample, parsed as JSON, in arrival order."""

    def __init__(self, fleet: str, connect: list[str]):
        conf = zenoh_config("peer", (), connect)
        conf.insert_json5("listen/endpoints", "[]")
        self.fleet = fleet
        self.session = zenoh.open(conf)
        self._q: queue.Queue = queue.Queue()
        # the callback only enqueues (zenoh-python: no blocking, no API calls in callbacks)
        self._sub = self.session.declare_subscriber(
            f"shoal/{fleet}/**", lambda s: self._q.put((str(s.key_expr), s.payload.to_bytes())))
        self.samples: list[tuple[str, dict]] = []

    def plans(self) -> list[dict]:
        return [d for k, d in self.samples if k.endswith("/plan")]

    def latest(self) -> dict[int, dict]:
        out: dict[int, dict] = {}
        for p in self.plans():
            if p["fish"] not in out or p["seq"] > out[p["fish"]]["seq"]:
                out[p["fish"]] = p
        return out

    def wait_until(self, done, timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                k, payload = self._q.get(timeout=0.2)
            except queue.Empty:
                k = None
            if k is not None:
                self.samples.append((k, json.loads(payload)))
            if done(self):
                return
        states = {f: p["status"] for f, p in self.latest().items()}
        raise AssertionError(f"{what}: not within {timeout_s} s; latest plan status per fish: {states}")

    def close(self) -> None:
        self._sub.undeclare()
        self.session.close()


class FleetRun:
    """Emulator + companion process(es) for one scenario, on ephemeral ports; everything stopped on exit.

    ``groups`` splits the fish among companion processes (``--fish``); process
    k listens on its own endpoint and connects to the endpoints of processes
    before it.
    """

    def __init__(self, tmp_path: Path, rows: int, cols: int, chart: np.ndarray, fish, groups=None,
                 uncharted=(), scenario: Path | None = None, planner: str = PLANNER):
        self.tmp = tmp_path
        self.fleet = f"e2e{free_port()}"
        self.goals = {fid: goal for fid, _, _, goal in fish}
        self.groups = groups or [sorted(self.goals)]
        self.base = free_port_base(max(self.goals) + 1)
        self.endpoints = [f"tcp/127.0.0.1:{free_port()}" for _ in self.groups]
        (tmp_path / "chart.map").write_text(format_movingai(chart))
        if scenario is None:
            scenario = tmp_path / "scenario.toml"
            scenario.write_text(scenario_toml(rows, cols, [(f, s, h) for f, s, h, _ in fish], uncharted))
        self.scenario = scenario
        self.configs = []
        for k, _ in enumerate(self.groups):
            path = tmp_path / f"fleet{k}.toml"
            path.write_text(fleet_toml(self.fleet, rows, cols, tmp_path / "chart.map",
                                       sorted(self.goals.items()), self.base, self.endpoints[k],
                                       self.endpoints[:k], planner))
            self.configs.append(path)
        self.summary_path = tmp_path / "summary.json"
        self.stack = ExitStack()
        self.sitl: Proc | None = None
        self.companions: list[Proc] = []
        self.recorder: Recorder | None = None

    def __enter__(self) -> FleetRun:
        try:
            self.sitl = self.stack.enter_context(Proc(python_module(
                "sitl", "--scenario", str(self.scenario), "--speedup", str(SPEEDUP), "--base-port", str(self.base),
                "--summary", str(self.summary_path), "--log", str(self.tmp / "truth.jsonl")), name="sitl"))
            self.sitl.wait_for("shoal-sitl ready", READY_S)
            for cfg, group in zip(self.configs, self.groups):
                args = ["--config", str(cfg)] + (["--fish", *map(str, group)] if len(self.groups) > 1 else [])
                comp = self.stack.enter_context(Proc(python_module("companion", *args), name=f"companion{group}"))
                comp.wait_for("companion ready", READY_S)
                self.companions.append(comp)
            self.recorder = Recorder(self.fleet, self.endpoints)
            self.stack.callback(self.recorder.close)
        except BaseException:
            self.stack.close()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.stack.close()

    def output(self) -> str:
        return "\n".join(c.output() for c in self.companions)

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

    def assert_arrived_without_collisions(self) -> None:
        truth = self.ground_truth()
        finals = {int(f): tuple(s["final_cell"]) for f, s in truth["fish"].items()}
        events = [ln for ln in (self.tmp / "truth.jsonl").read_text().splitlines() if '"collision"' in ln]
        assert (truth["collisions"], finals) == (0, self.goals), (truth, events)
        assert independent_conflicts(self.recorder.plans()) == []

    def shared_cells(self) -> set[tuple[int, int]]:
        """Cells that the plans of two or more fish pass: the check above had something to separate."""
        seen: dict[tuple[int, int], set[int]] = {}
        for p in self.recorder.plans():
            for c in p["cells"]:
                seen.setdefault((c[0], c[1]), set()).add(p["fish"])
        return {c for c, f in seen.items() if len(f) > 1}


# --------------------------------------------------------------------------
# Scenarios
# --------------------------------------------------------------------------


def corridor_chart() -> np.ndarray:
    """7 x 16: two open rooms joined by a one-cell corridor on row 3, columns 6..9."""
    chart = np.zeros((7, 16), bool)
    chart[:, 6:10] = True
    chart[3, 6:10] = False
    return chart


CORRIDOR_FISH = [  # (id, start, heading_deg, goal): each must cross to the other room
    (1, (0, 0), 135.0, (6, 15)),
    (2, (0, 15), 225.0, (6, 0)),
]
UNCHARTED = (3, 4)  # in front of the corridor on fish 1's side, 3+ cells from its start


def intersection_chart() -> np.ndarray:
    """11 x 11: a plus of two three-cell-wide streets crossing in the middle."""
    chart = np.ones((11, 11), bool)
    chart[4:7, :] = False
    chart[:, 4:7] = False
    return chart


INTERSECTION_FISH = [  # each crosses the square on its own lane
    (1, (4, 0), 90.0, (4, 10)),
    (2, (0, 6), 180.0, (10, 6)),
    (3, (6, 10), 270.0, (6, 0)),
    (4, (10, 4), 0.0, (0, 4)),
]


def test_two_fish_swap_through_a_corridor_share_obstacles_and_serve_late_joiners(tmp_path):
    with FleetRun(tmp_path, 7, 16, corridor_chart(), CORRIDOR_FISH, uncharted=[UNCHARTED]) as run:
        run.wait_all_reached()
        # (c) a late joiner: one get() returns every fish's current plan
        conf = zenoh_config("peer", (), run.endpoints)
        conf.insert_json5("listen/endpoints", "[]")
        with zenoh.open(conf) as late:
            replies = [json.loads(r.ok.payload.to_bytes())
                       for r in late.get(f"shoal/{run.fleet}/fish/*/plan", timeout=5.0) if r.ok is not None]
        latest = run.recorder.latest()
        assert sorted(replies, key=lambda p: p["fish"]) == [latest[1], latest[2]]
        assert [p["status"] for p in replies] == ["reached", "reached"]
        # (d) fish 1's sonar finds the uncharted cell; fish 2 hears of it and adds it to its own map
        reported = [d for k, d in run.recorder.samples if k == f"shoal/{run.fleet}/fish/1/obstacles"]
        assert any(list(UNCHARTED) in d["cells"] for d in reported), reported
        heard = [ln for ln in run.output().splitlines() if "fish 2: fish 1: obstacle cells added" in ln]
        assert any(list(UNCHARTED) in json.loads(ln.split("added ", 1)[1]) for ln in heard), run.output()[-4000:]
        run.assert_arrived_without_collisions()
        assert {(3, c) for c in range(6, 10)} <= run.shared_cells()  # both swam the corridor


def test_four_fish_cross_an_intersection(tmp_path):
    with FleetRun(tmp_path, 11, 11, intersection_chart(), INTERSECTION_FISH) as run:
        run.wait_all_reached()
        run.assert_arrived_without_collisions()
        assert {p["fish"] for p in run.recorder.plans()} == {1, 2, 3, 4}
        assert run.shared_cells() & {(r, c) for r in range(4, 7) for c in range(4, 7)}


def test_paper30_fleet_as_three_companion_processes(tmp_path):
    """The demo fleet (config/fleet.toml on paper30), one companion process per fish, peers over Zenoh."""
    import tomllib

    demo = tomllib.loads((ROOT / "config" / "fleet.toml").read_text())
    scenario = tomllib.loads((ROOT / "config" / "scenarios" / "paper30.toml").read_text())
    starts = {f["id"]: (tuple(f["start"]), f["heading_deg"]) for f in scenario["fish"]}
    fish = [(f["id"], *starts[f["id"]], tuple(f["goal"])) for f in demo["fish"]]
    planner = "[planner]\n" + "".join(f"{k} = {json.dumps(v)}\n" for k, v in demo["planner"].items())
    chart = load_map(ROOT / "config" / "maps" / "paper30.map")
    with FleetRun(tmp_path, 30, 30, chart, fish, groups=[[1], [2], [3]],
                  scenario=ROOT / "config" / "scenarios" / "paper30.toml", planner=planner) as run:
        run.wait_all_reached()
        run.assert_arrived_without_collisions()
        assert {p["fish"] for p in run.recorder.plans()} == {1, 2, 3}
