"""A companion that cannot get its fish going says why, once, and keeps trying: against the real emulator.

Each case starts the emulator and one companion process on ephemeral loopback
ports: a vehicle whose system id is not the fish's, a vehicle whose EKF never
gets an origin, a vehicle that refuses AUTO.
"""

from __future__ import annotations

import pytest
from procs import free_port, free_port_base, launch

from companion.launch import LaunchError, fleet_toml, grid_toml

pytestmark = pytest.mark.slow

SYSID_LINE = ("fish 2: tcp:127.0.0.1:{port} sends heartbeats from system 1 only; set the vehicle's MAV_SYSID "
              "(SYSID_THISMAV before ArduPilot 4.7) to 2 or change the fish id; still trying")


def scenario(sim: str) -> str:
    """One fish (system id 1) at [0, 0] on an open 5 x 5 grid, with the ``[sim]`` table given."""
    return grid_toml(5, 5) + "\n[[fish]]\nid = 1\nstart = [0, 0]\nheading_deg = 90.0\n\n[sim]\n" + sim


def start(tmp_path, procs, sim: str, companion: str = "", fish: int = 1):
    """The emulator (one fish, system id 1) and a companion for fish ``fish`` connected to it; the companion."""
    base = free_port_base(1)
    fleet = fleet_toml("diag", 5, 5, [(fish, (4, 4))], base, f"tcp/127.0.0.1:{free_port()}", planner=companion)
    fleet = fleet.replace(f"tcp:127.0.0.1:{base + 10 * (fish - 1)}", f"tcp:127.0.0.1:{base}")
    (tmp_path / "scenario.toml").write_text(scenario(sim))
    (tmp_path / "fleet.toml").write_text(fleet)
    procs.emulator(tmp_path / "scenario.toml", base_port=base, speedup=8, name="sitl")
    return procs.companion(tmp_path / "fleet.toml"), base


def test_a_vehicle_with_another_system_id_is_named_once_and_the_companion_keeps_trying(tmp_path):
    with launch() as procs:
        # fish 2's companion pointed at a vehicle still at system id 1, as a second ArduSub SITL starts
        comp, base = start(tmp_path, procs, "ekf_origin_delay_s = 1.0\n", fish=2)
        line = comp.wait_for("sends heartbeats from system", 30)
        with pytest.raises(LaunchError):  # watched 3 s longer: no second line
            comp.wait_count("sends heartbeats from system", 2, timeout_s=3)
        assert comp.running()
    assert line.endswith(SYSID_LINE.format(port=base))


def test_a_position_that_stays_invalid_is_explained_once(tmp_path):
    with launch() as procs:
        comp, _ = start(tmp_path, procs, "ekf_origin_delay_s = 3600.0\n", "[companion]\nposition_timeout_s = 3.0\n")
        line = comp.wait_for("position still not valid", 30)
        with pytest.raises(LaunchError):
            comp.wait_count("position still not valid", 2, timeout_s=3)
    assert "fish 1: position still not valid after 3 s: no position fix (GLOBAL_POSITION_INT has lat = lon = 0) " \
           "and no HOME_POSITION; the vehicle's EKF has no origin" in line
    assert "sends heartbeats" not in comp.output() and "no heartbeat" not in comp.output()


def test_auto_refused_for_longer_than_the_timeout_is_explained_once_and_retried(tmp_path):
    with launch() as procs:
        comp, _ = start(tmp_path, procs, "ekf_origin_delay_s = 1.0\nauto_refused_s = 3600.0\n",
                        "[companion]\nauto_timeout_s = 3.0\n")
        line = comp.wait_for("has refused AUTO", 60)
        comp.wait_for("AUTO still refused", 60)  # planned, uploaded and refused again: said quietly
    assert "fish 1: the vehicle has refused AUTO for 3 s (" in line and "retrying" in line
    assert sum("has refused AUTO" in ln for ln in comp.lines) == 1
