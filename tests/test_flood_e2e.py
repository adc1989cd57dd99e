"""A flood on the bus end to end: hostile payloads on the fleet's keys (`flood.Corpus`) while three fish cross.

One companion process serves the three fish, with a fleet key (plans are
HMAC-tagged). A flooder process (``tests/flood.py``) publishes `FLOOD`
hostile payloads (100,000 with ``SHOAL_LONG=1``) on the fleet's keys, from
the moment it hears the fleet, with blocking congestion control so that none
is dropped on the way. The verdict:

* the companion keeps running and exits cleanly; the emulator's ground truth
  has 0 collisions and every fish at its goal;
* the rejections the companion counts (``bus_rejected`` in its status) are
  exactly the payloads sent;
* no plan the fleet published was planned round a forged plan (every
  ``planned_round`` names a genuine plan of a fish of the fleet).

With ``SHOAL_LONG=1`` the same scenario also runs without the flood, and the
95th percentile of the planning times (from the companion's ``planned:`` log
lines; with the flood, only those while it lasted: the fish find their
positions late, `EKF_DELAY_S`, so that their first plans fall in it) must stay
within 2 x of it; on the default run it is only recorded (``planning.json``
next to the test), as the suite has no timed assertions.
"""

from __future__ import annotations

import json
import math
import os
import re
import sys
import time

import numpy as np
import pytest
from e2e import FleetRun, chart_scenario_toml
from flood import FORGED_SEQ
from procs import ROOT
from test_bus_loss_e2e import FISH, log_time

from companion import bus

pytestmark = pytest.mark.slow

ROWS, COLS = 10, 30
LONG = os.environ.get("SHOAL_LONG") == "1"
FLOOD = 100_000 if LONG else 20_000
KEY = bytes(range(32))
IDS = [f for f, *_ in FISH]
PLANNED = re.compile(r"fish \d+: planned: .*, ([0-9.]+) ms$")
# the fish find their positions this long (sim s) after the emulator starts: well after the flood has
# begun, so that their first plans are made during it
EKF_DELAY_S = 30.0
FLOOD_S = 600.0  # wall s the flood may take to be sent and taken in (a few hundred payloads a second)


def with_fleet_key(run: FleetRun, tmp_path) -> None:
    key_file = tmp_path / "fleet.key"
    key_file.write_text(KEY.hex())
    key_file.chmod(0o600)
    for path in run.configs:
        path.write_text(path.read_text().replace("[zenoh]\n", f'[zenoh]\nfleet_key_file = "{key_file}"\n'))


def genuine(k: str, d: dict) -> bool:
    """What the recorder keeps: the fleet's own payloads (the right schema, a fish of the fleet, valid
    fields, a plan with a valid tag); the flood's are left out of the verdict's inputs. The fields are
    checked before the tag, as the companion does: the flood's 5,000-cell plan is tagged with the fleet
    key, and would otherwise count as fish 1's latest plan (its seq is above any real one)."""
    parsed = bus.parse_key(k)
    if parsed is None or parsed[2] not in bus.TOPICS or parsed[1] not in IDS or d.get("fish") != parsed[1]:
        return False
    if d.get("schema") != bus.TOPICS[parsed[2]]:
        return False
    try:
        bus.VALIDATORS.get(parsed[2], dict)(d)
    except bus.PayloadError:
        return False
    return parsed[2] != "plan" or bus.verify(d, KEY)


def rejected(run: FleetRun) -> int:
    """The companion's count of rejected payloads, from the latest status it published."""
    latest = next((d for k, d in reversed(run.recorder.samples) if k.endswith("/status")), {})
    return sum(latest.get("bus_rejected", {}).values())


def planning_times(out: str, since: float, until: float) -> list[float]:
    """The planning time (s) of every route the companion computed between two wall times, from its
    ``planned: ... 1.7 ms`` log lines."""
    return sorted(float(m.group(1)) / 1e3 for ln in out.splitlines()
                  if (m := PLANNED.search(ln)) and since <= log_time(ln) <= until)


def p95(xs: list[float]) -> float:
    return xs[min(len(xs) - 1, round(0.95 * (len(xs) - 1)))]


def run_fleet(tmp_path, n_flood: int) -> tuple[list[float], int]:
    """One run; (planning times, payloads the companion counted as rejected)."""
    tmp_path.mkdir(exist_ok=True)
    scenario = tmp_path / "scenario.toml"
    scenario.write_text(chart_scenario_toml(ROWS, COLS, [(f, s, h) for f, s, h, _ in FISH]).replace(
        "ekf_origin_delay_s = 1.0", f"ekf_origin_delay_s = {EKF_DELAY_S}"))
    run = FleetRun(tmp_path, ROWS, COLS, np.zeros((ROWS, COLS), bool), FISH, scenario=scenario, accept=genuine)
    with_fleet_key(run, tmp_path)
    window = [-math.inf, math.inf]
    with run:
        if n_flood:
            flooder = run.procs.start("flooder", [sys.executable, str(ROOT / "tests" / "flood.py"), "--connect",
                                                  run.endpoints[0], "--fleet", run.fleet, "--key", KEY.hex(), "--fish",
                                                  *map(str, IDS), "--grid", str(ROWS), str(COLS), "-n", str(n_flood)],
                                      env={"PYTHONPATH": str(ROOT)})
            flooder.wait_for("flood: started", 60.0)
            window[0] = time.time()
        run.wait_all_reached(120.0)
        if n_flood:
            flooder.wait_for(f"flood sent {n_flood}", FLOOD_S)
            try:  # sent is queued on the way, not yet taken in: the companion takes each in its turn
                run.recorder.wait_until(lambda r: rejected(run) >= n_flood, FLOOD_S,
                                        f"{n_flood} hostile payloads counted")
            finally:
                (tmp_path / "companion.log").write_text(run.output())
            window[1] = time.time()
        count = rejected(run)
        assert count == n_flood, (count, n_flood)
        run.assert_arrived_without_collisions()  # the companion exited 0 too
    newest = {f: p["seq"] for f, p in run.recorder.latest().items()}  # its first plan may have gone unheard
    for p in run.recorder.plans():
        for fish, seq in (p.get("planned_round") or {}).items():
            assert int(fish) in IDS and seq != FORGED_SEQ and seq <= newest[int(fish)], p
    out = run.output()
    (tmp_path / "companion.log").write_text(out)
    return planning_times(out, *window), count


def test_a_flood_of_hostile_payloads_is_counted_and_the_fleet_goes_on(tmp_path):
    flooded, count = run_fleet(tmp_path / "flood", FLOOD)
    assert count == FLOOD
    figures = {"flood": FLOOD, "planning_p95_ms_flood": round(p95(flooded) * 1e3, 2), "plans_flood": len(flooded)}
    if LONG:
        quiet, quiet_count = run_fleet(tmp_path / "quiet", 0)
        assert quiet_count == 0
        figures.update(planning_p95_ms_quiet=round(p95(quiet) * 1e3, 2), plans_quiet=len(quiet))
    (tmp_path / "planning.json").write_text(json.dumps(figures))
    if LONG:
        assert p95(flooded) <= 2 * p95(quiet), figures
