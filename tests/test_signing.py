"""MAVLink 2 signing end to end.

The emulator's fish holds a key from ``signing_key_file``; the companion's
`VehicleLink` holds the same key. A ground station without a key, and one with
a wrong key, can neither upload a mission, nor arm, nor change the mode: the
keyed link's download and heartbeats show nothing changed. Key files with the
wrong mode or length are refused with one `ConfigError` naming file and field.
"""

from __future__ import annotations

import os
import time

import pytest
from mavfakes import GRID10, Ground, until
from mavfakes import grid10_mission as mission
from procs import Proc, free_port_base, python_module

from companion.config import ConfigError, load_fleet
from companion.mavlink import MODE_AUTO, MODE_MANUAL, mavlink
from companion.mavlink.link import VehicleLink
from companion.mavlink.mission import Endpoints, MissionUpload
from sitl.scenario import load_scenario

KEY = bytes(range(1, 33))
SCENARIO = """
[grid]
rows = 10
cols = 10
cell_m = 1.0
origin = [33.8103, -118.3939]
depth_m = 2.0

[[fish]]
id = 1
start = [1, 1]
signing_key_file = "fish1.key"

[sim]
ekf_origin_delay_s = 1.0
"""
FLEET = """
[grid]
rows = 10
cols = 10
origin = [33.8103, -118.3939]

[[fish]]
id = 1
connection = "tcp:127.0.0.1:5760"
goal = [8, 8]
signing_key_file = "fish1.key"
"""


def key_file(tmp_path, text: str = KEY.hex(), mode: int = 0o600):
    path = tmp_path / "fish1.key"
    path.write_text(text)
    os.chmod(path, mode)
    return path


def attack(g: Ground, items) -> bool:
    """Try an upload, an arm and AUTO from ``g``; True if any got an answer."""
    up = MissionUpload(items, Endpoints(1, own_component=190))
    for msg in up.start(time.monotonic()):
        g.conn.mav.send(msg)
    g.conn.mav.command_long_send(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    g.conn.mav.command_long_send(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0,
                                 mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MODE_AUTO, 0, 0, 0, 0, 0)
    g.conn.mav.set_mode_send(1, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MODE_AUTO)
    deadline = time.monotonic() + 2.0
    while time.monotonic() < deadline:
        msg = g.conn.recv_match(type=["MISSION_REQUEST", "MISSION_REQUEST_INT", "MISSION_ACK", "COMMAND_ACK"],
                                blocking=True, timeout=0.1)
        if msg is not None and msg.get_srcSystem() == 1:
            return True
    return False


@pytest.mark.slow
def test_keyed_link_works_and_attackers_without_the_right_key_change_nothing(tmp_path):
    key_file(tmp_path)
    scenario = tmp_path / "signed.toml"
    scenario.write_text(SCENARIO)
    base = free_port_base(1)
    with Proc(python_module("sitl", "--scenario", str(scenario), "--base-port", str(base), "--speedup", "2"),
              name="sitl") as proc:
        proc.wait_for("shoal-sitl ready", timeout_s=30)
        with VehicleLink(f"tcp:127.0.0.1:{base}", sysid=1, signing_key=KEY) as lk:
            home = lk.wait_position(30.0).home
            good = mission([(2, 2), (2, 7), (7, 7)])
            assert lk.check_upload(lk.upload_mission(good, timeout_s=10.0)).ok
            plain, wrong = Ground(base), Ground(base)
            wrong.conn.setup_signing(bytes(32), sign_outgoing=True)
            try:
                evil = mission([(8, 8), (8, 1)])
                refusals = {name: not attack(g, evil) for name, g in (("unsigned", plain), ("wrong key", wrong))}
            finally:
                plain.conn.close()
                wrong.conn.close()
            assert refusals == {"unsigned": True, "wrong key": True}
            held = lk.download_mission(timeout_s=10.0)
            assert len(held) == len(good) and all(a.matches(b) for a, b in zip(good[1:], held[1:]))
            assert (lk.state.armed, lk.state.custom_mode) == (False, MODE_MANUAL)
            heard = lk.state.heartbeat.time_s
            until(lambda: lk.state.heartbeat.time_s > heard, what="a fresh heartbeat")
            assert (lk.state.armed, lk.state.custom_mode) == (False, MODE_MANUAL)
            lk.arm()
            lk.set_mode_until_accepted(MODE_AUTO, timeout_s=20.0)
            until(lambda: lk.state.armed and lk.state.custom_mode == MODE_AUTO, what="armed in AUTO")
        line = proc.wait_for("refused an unsigned or wrongly signed message", timeout_s=5)
    assert (home.lat, home.lon) == pytest.approx(GRID10.cell_latlon((1, 1)), abs=1e-6)
    print(f"\nsigning: unsigned and wrong-key clients refused (upload, arm, AUTO); log: {line}")


@pytest.mark.parametrize("loader, text", [(load_scenario, SCENARIO), (load_fleet, FLEET)], ids=["scenario", "fleet"])
@pytest.mark.parametrize("mode, content, message", [
    (0o644, KEY.hex(), "has mode 0o644"),
    (0o600, KEY.hex()[:40], "key must be 32 bytes (64 hex digits), got 20 bytes"),
    (0o600, "not hex", "key must be hexadecimal"),
])  # fmt: skip
def test_bad_key_files_are_one_line_config_errors_naming_file_and_field(tmp_path, loader, text, mode, content, message):
    key_file(tmp_path, content, mode)
    path = tmp_path / "config.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as err:
        loader(path)
    msg = str(err.value)
    assert msg.startswith(f"{path}: fish[0].signing_key_file: ") and message in msg and "\n" not in msg
