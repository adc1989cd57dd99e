"""What the companion counts as rejected input and what as skipped (pure: readings into a fish's core).

A ping before the vehicle's first position is not bad input: a sonar pings from
power-on, before the EKF has an origin. Only a message whose fields make no
scan is rejected.
"""

from companion.agent import events as ev
from companion.agent.core import FishCore
from companion.config import load_fleet
from companion.fleet import FleetState
from companion.mavlink.link import GlobalPosition, ObstacleReading, VehicleState

FLEET = """
fleet = "t"
[grid]
rows = 10
cols = 10
origin = [33.8, -118.4]
[[fish]]
id = 1
connection = "tcp:127.0.0.1:1"
goal = [0, 9]
"""


def reading(state: VehicleState, increment_deg: float = 5.0) -> ObstacleReading:
    """A ping of 3 sectors that see nothing within 5 m, with the pose the link had when it arrived."""
    return ObstacleReading(time_s=1.0, fleet_time_s=None, time_usec=0, frame=12, distances_cm=(501, 501, 501),
                           increment_deg=increment_deg, angle_offset_deg=-5.0, min_distance_cm=10,
                           max_distance_cm=500, position=state.position, local=None, heading_deg=state.heading_deg)


def test_pings_before_the_first_position_are_skipped_and_malformed_ones_rejected(tmp_path):
    (tmp_path / "fleet.toml").write_text(FLEET)
    cfg = load_fleet(tmp_path / "fleet.toml")
    core = FishCore(cfg, cfg.fish[0], None, FleetState({1: 1}, 30.0), seq=1)
    no_pose = VehicleState(sysid=1)
    lat, lon = cfg.grid.cell_latlon((5, 5))
    posed = VehicleState(sysid=1, position=GlobalPosition(1.0, lat, lon, 2.0, -2.0, 0.0, 0.0, 0.0, 0.0),
                         heading_deg=0.0)
    readings = (reading(no_pose), reading(no_pose), reading(posed, increment_deg=0.0), reading(posed))
    core.handle(ev.SonarReadings(ev.VehicleView(1.0, 1.0, posed), readings))
    status = core.mem.status(ev.VehicleView(1.0, 1.0, posed))
    assert (status.sonar_skipped, status.sonar_rejected) == (2, 1)
