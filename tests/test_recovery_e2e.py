"""Recovery end to end: a vehicle link that goes silent, a companion peer that dies.

The tests run on `e2e.FleetRun`: the emulator with ``--summary`` on
ephemeral ports, real companion processes, and a test-owned Zenoh session
recording every sample under ``shoal/<fleet>/**``. The verdicts come from the
recorded samples, the companions' log lines and the emulator's summary (final
cells == goals, 0 collisions), plus the margin-0 vertex/swap check of
`e2e.independent_conflicts` over every plan published.

* Lost link: fish 2's emulator goes silent for ``SILENT_SIM_S`` sim seconds
  (``[link] silent``) while it swims; its companion must report ``lost``, then
  its previous state and a "link back" replan, with no manual step. Fish 1,
  in the same process, keeps publishing and planning meanwhile, around fish
  2's last plan.
* Peer killed: three companion processes, one fish each; fish 3's process is
  SIGKILLed under way. Its liveliness token disappears (the test's own
  liveliness subscriber and "fish 3 left the bus" in fish 1's log), a new
  process with the same config rejoins (token again, "fish 3 joined the bus",
  new plans) and all three arrive.
"""

from __future__ import annotations

import queue
import signal
import time

import numpy as np
import pytest
from e2e import FleetRun, chart_scenario_toml, pair_conflicts

from companion.launch import Child

pytestmark = pytest.mark.slow

# 10 x 30 open water; the two fish cross on the diagonals, ~31 cells each (~40 sim s at 0.8 m/s)
OPEN_ROWS, OPEN_COLS = 10, 30
CROSSING_FISH = [  # (id, start, heading_deg, goal)
    (1, (1, 0), 90.0, (8, 29)),
    (2, (8, 0), 90.0, (1, 29)),
]
# sim seconds (speedup 4: 6 wall s). The fish set off ~4 sim s after the emulator starts and arrive
# ~45 sim s in; silence is noticed after 3 wall s = 12 sim s, so "lost" shows from ~26 to ~38.
SILENT_T1_S, SILENT_T2_S = 14.0, 38.0

THREE_FISH = [
    (1, (0, 0), 90.0, (9, 29)),
    (2, (9, 0), 90.0, (0, 29)),
    (3, (5, 0), 90.0, (5, 29)),
]


def statuses(run: FleetRun, fish: int) -> list[tuple[int, dict]]:
    """(sample index, payload) of every status of ``fish``, in arrival order."""
    suffix = f"/fish/{fish}/status"
    return [(i, d) for i, (k, d) in enumerate(run.recorder.samples) if k.endswith(suffix)]


def samples_of(run: FleetRun, fish: int, topic: str) -> list[tuple[int, dict]]:
    suffix = f"/fish/{fish}/{topic}"
    return [(i, d) for i, (k, d) in enumerate(run.recorder.samples) if k.endswith(suffix)]


def test_lost_link_is_reported_recovered_and_the_other_fish_keeps_going(tmp_path):
    scenario = tmp_path / "scenario.toml"
    scenario.write_text(chart_scenario_toml(OPEN_ROWS, OPEN_COLS, [(f, s, h) for f, s, h, _ in CROSSING_FISH])
                        + f"\n[link]\nsilent = [[2, {SILENT_T1_S}, {SILENT_T2_S}]]\n")
    chart = np.zeros((OPEN_ROWS, OPEN_COLS), bool)
    with FleetRun(tmp_path, OPEN_ROWS, OPEN_COLS, chart, CROSSING_FISH, scenario=scenario) as run:
        def back_from_lost(r) -> bool:
            states = [d["state"] for _, d in statuses(run, 2)]
            return "lost" in states and any(s != "lost" for s in states[states.index("lost") + 1:])

        run.recorder.wait_until(back_from_lost, 40.0, "fish 2 lost and back")
        run.wait_all_reached()
        run.assert_arrived_without_collisions()
        out = run.output()

    st2 = statuses(run, 2)
    states2 = [d["state"] for _, d in st2]
    k_lost = states2.index("lost")
    assert states2[k_lost - 1] == "running", states2  # it was under way when it went silent
    i_lost = st2[k_lost][0]
    i_back, back = next((i, d) for i, d in st2[k_lost + 1:] if d["state"] != "lost")
    assert (back["state"], back["detail"]) == ("running", "link back"), st2
    assert "fish 2: replan: link back" in out or "fish 2: link back" in out, out[-3000:]

    # fish 2 continues by itself: a new plan after the link came back, and its last one is "reached"
    plans2 = samples_of(run, 2, "plan")
    before = [d for i, d in plans2 if i < i_lost]
    after = [d for i, d in plans2 if i > i_back]
    assert before and after, plans2
    assert any(d["status"] == "planned" and d["start"] != before[-1]["start"] for d in after), after
    assert after[-1]["status"] == "reached"

    # fish 1 kept going meanwhile: poses with its own link ok, and none of fish 2 (it was silent)
    poses1 = [d for i, d in samples_of(run, 1, "pose") if i_lost < i < i_back]
    assert len(poses1) >= 4 and all(d["link"] == "ok" and d["state"] != "lost" for d in poses1), poses1
    assert not [i for i, _ in samples_of(run, 2, "pose") if i_lost < i < i_back]
    # whatever fish 1 planned while fish 2 was silent respects fish 2's last plan (margin 0)
    last2 = before[-1]
    for p1 in [d for i, d in samples_of(run, 1, "plan") if i_lost < i < i_back]:
        assert pair_conflicts(p1, last2, (p1["stamp"], float("inf"))) == [], (p1, last2)


def test_killed_peer_restarts_and_rejoins_the_fleet(tmp_path):
    chart = np.zeros((OPEN_ROWS, OPEN_COLS), bool)
    with FleetRun(tmp_path, OPEN_ROWS, OPEN_COLS, chart, THREE_FISH, groups=[[1], [2], [3]]) as run:
        alive: queue.Queue = queue.Queue()
        # the callback only enqueues (zenoh-python: no blocking, no API calls in callbacks)
        sub = run.recorder.session.liveliness().declare_subscriber(
            f"shoal/{run.fleet}/fish/*/alive", lambda s: alive.put((str(s.key_expr), str(s.kind))), history=True)
        run.stack.callback(sub.undeclare)
        key3 = f"shoal/{run.fleet}/fish/3/alive"
        # under way: mission uploaded, armed, AUTO (the recorder may have missed that first plan)
        for fid, comp in enumerate(run.companions, 1):
            comp.wait_for(f"fish {fid}: running (plan", 30.0)
        wait_alive(alive, key3, "PUT", 10.0)
        for comp in run.companions[:2]:
            comp.wait_for("fish 3 joined the bus", 10.0)

        kill_fish_3(run)
        wait_alive(alive, key3, "DELETE", 10.0)
        for comp in run.companions[:2]:
            comp.wait_for("fish 3 left the bus", 10.0)
        n_samples = len(run.recorder.samples)
        again = restart_fish_3(run)
        wait_alive(alive, key3, "PUT", 20.0)
        for comp in run.companions[:2]:  # each peer sees the new token in its own time
            comp.wait_count("fish 3 joined the bus", 2, 10.0)
            assert sum("fish 3 joined the bus" in ln for ln in comp.lines) == 2, comp.output()[-3000:]
        try:
            run.recorder.wait_until(lambda r: any(k.endswith("/fish/3/plan") for k, _ in r.samples[n_samples:]),
                                    20.0, "a plan of the restarted fish 3")
        except AssertionError as exc:
            raise AssertionError(f"{exc}\nrestarted companion:\n{again.output()[-4000:]}") from None
        run.wait_all_reached()
        run.assert_arrived_without_collisions()
    plans3 = [d for k, d in run.recorder.samples[n_samples:] if k.endswith("/fish/3/plan")]
    assert plans3[-1]["status"] == "reached", plans3  # the restarted process took fish 3 to its goal


def kill_fish_3(run: FleetRun) -> None:
    assert run.companions[2].kill() == -signal.SIGKILL


def restart_fish_3(run: FleetRun) -> Child:
    """The same command line again; it replaces the killed one in ``run.companions`` (stopped at exit)."""
    return run.restart_companion(2, "companion[3] again")


def test_fish_that_arrived_while_its_companion_was_down_is_reached_after_restart(tmp_path):
    chart = np.zeros((OPEN_ROWS, OPEN_COLS), bool)
    with FleetRun(tmp_path, OPEN_ROWS, OPEN_COLS, chart, THREE_FISH, groups=[[1], [2], [3]]) as run:
        run.companions[2].wait_for("fish 3: running (plan", 30.0)  # uploaded, armed, AUTO
        kill_fish_3(run)
        truth = tmp_path / "truth.jsonl"
        deadline = time.monotonic() + 30.0
        while '"mission_complete","fish":3' not in truth.read_text().replace(" ", ""):
            if time.monotonic() > deadline:  # a failed precondition, not the behaviour under test
                pytest.fail("precondition: fish 3 did not complete its mission with its companion down")
            time.sleep(0.2)  # polling a file the emulator appends to, with a deadline
        again = restart_fish_3(run)
        try:
            run.wait_all_reached(15.0)
        except AssertionError as exc:
            raise AssertionError(f"{exc}\nrestarted companion:\n{again.output()[-3000:]}") from None
        run.assert_arrived_without_collisions()


def wait_alive(alive: queue.Queue, key: str, kind: str, timeout_s: float) -> None:
    """Poll the liveliness queue until ``key`` shows ``kind`` ("PUT" or "DELETE"), with a deadline."""
    deadline = time.monotonic() + timeout_s
    seen = []
    while time.monotonic() < deadline:
        try:
            k, s = alive.get(timeout=0.2)
        except queue.Empty:
            continue
        seen.append((k, s))
        if k == key and s.endswith(kind):
            return
    raise AssertionError(f"liveliness {kind} of {key} not seen within {timeout_s} s; seen {seen}")
