"""The companion's replan requests (companion.daemon.FishAgent): debounce, urgency and the rate limit.

Pure logic on one agent built from config/fleet.toml; the link, planner and bus
are never touched (replan() is stubbed where the rate limit lets one through).
"""

import math
import time
from pathlib import Path
from types import SimpleNamespace

import pytest

from companion.config import load_fleet
from companion.daemon import URGENT_REPLAN_FACTOR, FishAgent
from companion.fleet import FleetState

CONFIG = Path(__file__).resolve().parent.parent / "config" / "fleet.toml"


@pytest.fixture
def agent():
    cfg = load_fleet(CONFIG)
    return FishAgent(cfg, cfg.fish[0], None, FleetState({f.id: f.priority for f in cfg.fish}, 30.0), bus=None)


def test_triggers_in_the_debounce_window_join_the_first(agent):
    debounce = agent.cfg.companion.replan_debounce_s
    agent.request_replan("vertex conflict", now=100.0, urgent_at=500.0)
    agent.request_replan("running late", now=100.05)
    assert (agent.replan_due, agent.replan_reason, agent.replan_urgent_at) == (100.0 + debounce, "vertex conflict", 500.0)


def test_a_more_urgent_trigger_brings_its_reason_and_urgency(agent):
    agent.request_replan("vertex conflict", now=100.0, urgent_at=500.0)
    agent.request_replan("obstacle at [3, 4] near the path", now=100.02, urgent_at=-math.inf)
    assert agent.replan_reason == "obstacle at [3, 4] near the path" and agent.replan_urgent_at == -math.inf
    assert agent.replan_due == 100.0 + agent.cfg.companion.replan_debounce_s  # still the first trigger's time


def test_a_zero_delay_trigger_brings_the_replan_forward(agent):
    agent.request_replan("obstacle", now=100.0, urgent_at=-math.inf)
    agent.request_replan("obstacle close ahead", now=100.01, urgent_at=-math.inf, delay_s=0.0)
    assert agent.replan_due == 100.01


def _fill(agent, n, now):
    agent.recent_replans.extend([now - 1.0] * n)


def test_the_rate_limit_defers_what_is_not_urgent_and_lets_urgent_replans_through(agent, monkeypatch):
    limit = agent.cfg.companion.max_replans_per_min
    ran = []
    monkeypatch.setattr(agent, "cell", lambda: (0, 0))
    monkeypatch.setattr(agent, "_plan", lambda start: ran.append(start))  # returns None: the agent would hold
    monkeypatch.setattr(agent, "_hold", lambda cell, why: None)
    now = time.monotonic()
    _fill(agent, limit, now)
    agent.replan("vertex conflict", urgent=False)
    assert ran == [] and agent.replan_reason == "vertex conflict" and agent.replan_due > now  # deferred a second
    agent.replan_due = None
    agent.replan("obstacle at [1, 1] near the path", urgent=True)
    assert ran == [(0, 0)]
    _fill(agent, URGENT_REPLAN_FACTOR * limit - len(agent.recent_replans), now)
    agent.replan("obstacle at [1, 2] near the path", urgent=True)
    assert ran == [(0, 0)]  # a loop: even urgent replans wait beyond twice the limit


def test_an_obstacle_another_fish_reports_next_to_itself_is_merged(agent, monkeypatch):
    # fish 2 stopped 1 cell from the rock it found and reported it; the cells round fish 2 are
    # left out of this fish's own sonar (they echo fish 2), but not out of fish 2's report
    # (fleet16: fish 16 never learnt of fish 3's rock and swam into it)
    from types import SimpleNamespace

    monkeypatch.setattr(agent, "cell", lambda: (10, 10))
    agent.link = SimpleNamespace(fleet_time=lambda: 100.0)
    agent.fleet.update_pose({"fish": 2, "row": 12, "col": 13})
    assert (12, 12) in agent._ignore_cells()
    agent.events.put(("obstacles", {"fish": 2, "cells": [[12, 12]], "cleared": []}))
    agent._ingest_events()
    assert agent.world.blocked[12, 12]


def test_a_lower_priority_fish_binds_only_when_it_planned_round_this_fishs_current_plan(agent):
    agent.link = SimpleNamespace(fleet_time=lambda: 100.0)  # the fleet clock is all this reads of the link
    agent.plan = {"fish": 1, "seq": 7, "status": "planned", "cells": [[0, 0]], "times": [100.0]}
    cells, times = [[5, 0], [5, 1], [5, 2], [5, 3], [5, 4]], [100.0, 101.0, 102.0, 103.0, 104.0]

    def other(**extra):
        p = {"fish": 2, "seq": 3, "status": "planned", "cells": cells, "times": times, **extra}
        agent.fleet.update_plan(p)
        return p

    # fish 2 (lower priority) planned round plan 7 of fish 1 and still runs into it: it cannot give
    # way in time, so fish 1 keeps clear of its next 2 cells of travel (2.5 s at 0.8 m/s)
    bound = agent._binding(other(planned_round={"1": 7}))
    assert bound["cells"] == [[5, 0], [5, 1], [5, 2]] and bound["until"] == 103.0
    # it planned round an older plan of fish 1 (both replanned at once): it gives way on hearing plan 7
    assert agent._binding(other(planned_round={"1": 6})) is None
    assert agent._binding(other(planned_round={})) is None
    # a plan that does not say what it planned round (a resumed mission) binds
    assert agent._binding(other())["cells"] == [[5, 0], [5, 1], [5, 2]]
    # a fish that stopped binds with all its plan, whatever it planned round
    still = other(status="no_path", planned_round={})
    assert agent._binding(still) is still
