"""One emulated fish: an ArduSub-like autopilot with its modes, commands, mission and telemetry.

The vehicle is sans-IO like the mission protocol: `sitl.commands.handle_message`
applies one decoded message from a link, `Vehicle.step` advances the physics by
one sim step, `Vehicle.telemetry` emits what is due; everything to send is queued in
``outbox`` as `sitl.missions.Reply` (link None = every client), and ground-truth
events in ``events``. The server (`sitl.server`) moves bytes.

Behaviour copied from ArduSub SITL:

* position invalid until ``ekf_origin_delay_s`` of sim time: GLOBAL_POSITION_INT
  carries lat = lon = 0, no LOCAL_POSITION_NED, no HOME_POSITION, AUTO refused
  (MAV_RESULT_FAILED); then home is set at the start position (surface) and
  STATUSTEXT "EKF3 IMU0 origin set" is sent; AUTO is refused the same way until
  ``auto_refused_s`` of sim time (a position estimate not good enough for AUTO);
* AUTO also needs a mission with at least one item after home;
* SET_MODE (the message) is acknowledged with COMMAND_ACK command = 11, as
  ArduPilot does; MAV_CMD_DO_SET_MODE needs MAV_MODE_FLAG_CUSTOM_MODE_ENABLED;
* in AUTO and armed the fish follows the straight segments between waypoints;
  disarming ends the mission run (the fish stops; enter AUTO or send
  MAV_CMD_MISSION_START to resume from the current item); at the last item it
  holds position (event ``mission_complete``); a MAV_CMD_NAV_WAYPOINT with a
  hold time (param1, seconds) keeps the fish at that waypoint for that long
  after MISSION_ITEM_REACHED, as ArduSub does (the companion plans waits so);
* a new mission accepted while swimming one restarts the run at item 1, so a
  companion that replans mid-mission need not restart it by hand;
* every other mode holds position.

The fish moves as `sitl.motion` models it and reports itself with the messages
`sitl.telemetry` builds.
"""

from __future__ import annotations

import enum
import logging
import math
from collections.abc import Callable

import numpy as np

from companion.mavlink import ARDUSUB_MODES, AUTOPILOT_COMPONENT, MODE_AUTO, MODE_MANUAL, mavlink
from companion.mavlink.mission import MissionItem
from sitl import telemetry
from sitl.fences import FenceServer
from sitl.missions import NAV_COMMANDS, Area, MissionServer, Reply
from sitl.motion import Guidance, Pose
from sitl.params import Param, ParamTable
from sitl.scenario import FishConfig, Scenario
from sitl.streams import DEFAULT_RATES_HZ, StreamRates

log = logging.getLogger(__name__)

M = mavlink
LOOKAHEAD_CELLS = 0.5
WAYPOINT_MARGIN_CELLS = 2.0  # waypoints accepted up to this far outside the grid
MODE_NAMES = {v: k for k, v in ARDUSUB_MODES.items()} | {2: "ALT_HOLD"}
KNOWN_MODES = frozenset(MODE_NAMES)


class MissionRun(enum.Enum):
    """Where a mission run is; each value is the MISSION_STATE that MISSION_CURRENT reports for it."""

    IDLE = M.MISSION_STATE_NOT_STARTED  # not started, paused, or ended by disarming
    ACTIVE = M.MISSION_STATE_ACTIVE
    COMPLETE = M.MISSION_STATE_COMPLETE


class Vehicle:
    """The autopilot of one fish; see the module docstring for its behaviour."""

    def __init__(self, cfg: FishConfig, scenario: Scenario, unix_start_s: float):
        self.cfg = cfg
        self.id = cfg.id
        self.grid = scenario.grid
        self.sim = scenario.sim
        self.unix_start_s = unix_start_s
        self.t_s = 0.0
        north, east = self.grid.cell_center_ne(cfg.start)
        self.pose = Pose(north, east, self.grid.depth_m, cfg.heading_deg)
        self.home_ne = (north, east)
        self.armed = False
        self.mode = MODE_MANUAL
        self.run = MissionRun.IDLE
        self.ekf_ready = False
        self.guidance = Guidance(cfg.speed_mps, cfg.turn_rate_dps, scenario.mission.acceptance_radius_m,
                                 LOOKAHEAD_CELLS * self.grid.cell_m)
        self.sonar = cfg.sonar
        self.origin_ne = (north, east)
        self.hold_until_s: float | None = None  # sim time at which a waypoint hold (param1) ends
        self.distance_m = 0.0
        self.items_reached = 0
        area = Area.of_grid(self.grid, WAYPOINT_MARGIN_CELLS * self.grid.cell_m)
        no_home = MissionItem(frame=M.MAV_FRAME_GLOBAL, command=M.MAV_CMD_NAV_WAYPOINT, x=0, y=0, z=0.0)
        self.mission = MissionServer(self.id, AUTOPILOT_COMPONENT, no_home, area,
                                     scenario.mission.request_int, scenario.mission.max_items,
                                     scenario.mission.upload_timeout_s)
        self.fence = FenceServer(self.id, AUTOPILOT_COMPONENT, request_int=scenario.mission.request_int,
                                 upload_timeout_s=scenario.mission.upload_timeout_s, items=cfg.fence)
        self.streams = StreamRates({**DEFAULT_RATES_HZ, M.MAVLINK_MSG_ID_OBSTACLE_DISTANCE: self.sonar.rate_hz})
        self.params = self._param_table()
        self.outbox: list[Reply] = []
        self.events: list[dict] = []

    # ------------------------------------------------------------------
    # Clock and state helpers
    # ------------------------------------------------------------------

    @property
    def time_boot_ms(self) -> int:
        return round(self.t_s * 1000)

    @property
    def unix_usec(self) -> int:
        """The UNIX time the vehicle reports: sim time on the fleet clock, off by ``[[fish]] clock_offset_s``."""
        return round((self.unix_start_s + self.t_s + self.cfg.clock_offset_s) * 1e6)

    @property
    def reported_ne(self) -> tuple[float, float]:
        """Where the vehicle says it is: its position, off during a ``[[fish]] glitches`` entry."""
        dn, de = self.cfg.glitch_at(self.t_s)
        return self.pose.north_m + dn, self.pose.east_m + de

    @property
    def cell(self) -> tuple[int, int]:
        return self.grid.ne_to_cell(self.pose.north_m, self.pose.east_m)

    @property
    def latlon(self) -> tuple[float, float]:
        return self.grid.ne_to_latlon(self.pose.north_m, self.pose.east_m)

    @property
    def swimming(self) -> bool:
        return self.armed and self.mode == MODE_AUTO and self.run == MissionRun.ACTIVE

    def send(self, msg, link: int | None = None) -> None:
        self.outbox.append(Reply(link, msg))

    def statustext(self, text: str, severity: int = M.MAV_SEVERITY_INFO) -> None:
        self.send(M.MAVLink_statustext_message(severity, text.encode()[:50], 0, 0))

    def event(self, name: str, **fields) -> None:
        self.events.append({"t": round(self.t_s, 3), "event": name, "fish": self.id, **fields})

    def drain(self) -> list[Reply]:
        out, self.outbox = self.outbox, []
        return out

    # ------------------------------------------------------------------
    # Physics
    # ------------------------------------------------------------------

    def step(self, dt: float, t_s: float) -> None:
        """Advance the fish by ``dt`` sim seconds, to sim time ``t_s``."""
        self.t_s = t_s
        if not self.ekf_ready and self.t_s >= self.sim.ekf_origin_delay_s:
            self._set_ekf_origin()
        before = self.pose.ne
        if self.swimming:
            self._swim(dt)
        else:
            self.pose.stop()
        self.distance_m += math.hypot(self.pose.north_m - before[0], self.pose.east_m - before[1])

    def _set_ekf_origin(self) -> None:
        self.ekf_ready = True
        lat, lon = self.grid.ne_to_latlon(*self.home_ne)
        self.mission.set_home(lat, lon, 0.0)
        self.statustext("EKF3 IMU0 origin set")
        self.send(telemetry.home_position(self))

    def _swim(self, dt: float) -> None:
        if self.hold_until_s is not None:  # NAV_WAYPOINT param1: hold at the reached waypoint
            self.pose.stop()
            if self.t_s >= self.hold_until_s:
                self.hold_until_s = None
                self._advance()
            return
        item = self._current_item()
        if item is None:
            return
        target = self.grid.latlon_to_ne(item.lat, item.lon)
        if self.guidance.follow(self.pose, self.origin_ne, target, max(0.0, -item.z), dt):
            self._reached(item, target)

    def _current_item(self) -> MissionItem | None:
        """The navigation item being flown; DO_ items before it are applied on the way."""
        items = self.mission.items
        while self.run == MissionRun.ACTIVE and 0 < self.mission.current_seq < len(items):
            item = items[self.mission.current_seq]
            if item.command in NAV_COMMANDS:
                return item
            self._apply_do(item)
            self._advance()
        return None

    def _apply_do(self, item: MissionItem) -> None:
        if item.command == M.MAV_CMD_DO_CHANGE_SPEED and item.param2 > 0:
            self.guidance.cruise_mps = item.param2

    def _reached(self, item: MissionItem, target: tuple[float, float]) -> None:
        """``item``, the current one (`_current_item`), is reached."""
        seq = self.mission.current_seq
        self.items_reached += 1
        self.send(M.MAVLink_mission_item_reached_message(seq))
        self.statustext(f"Reached command #{seq}")
        self.event("item_reached", seq=seq, cell=list(self.cell))
        self.origin_ne = target
        if item.command == M.MAV_CMD_NAV_WAYPOINT and item.param1 > 0:
            self.hold_until_s = self.t_s + item.param1
        else:
            self._advance()

    def _advance(self) -> None:
        self.mission.current_seq += 1
        if self.mission.current_seq >= len(self.mission.items):
            self.mission.current_seq = len(self.mission.items) - 1
            self.run = MissionRun.COMPLETE
            self.event("mission_complete", items=len(self.mission.items) - 1, cell=list(self.cell))
        self.send(telemetry.mission_current(self))

    # ------------------------------------------------------------------
    # Modes and mission runs
    # ------------------------------------------------------------------

    def set_mode(self, custom_mode: int) -> int:
        """Enter an ArduSub mode; returns a MAV_RESULT."""
        if custom_mode not in KNOWN_MODES:
            return M.MAV_RESULT_FAILED
        if custom_mode == MODE_AUTO:
            return self.start_mission(None)
        self.mode = custom_mode
        self.run = MissionRun.IDLE if self.run == MissionRun.ACTIVE else self.run
        self.event("mode", mode=MODE_NAMES[custom_mode])
        log.info("fish %d: mode %d", self.id, custom_mode)
        return M.MAV_RESULT_ACCEPTED

    def start_mission(self, first_seq: int | None) -> int:
        """Enter AUTO and swim from ``first_seq`` (None: resume the current item, or 1 after completion)."""
        if not self.ekf_ready or len(self.mission.items) < 2 or self.t_s < self.sim.auto_refused_s:
            return M.MAV_RESULT_FAILED
        seq = self.mission.current_seq if first_seq is None else first_seq
        if self.run == MissionRun.COMPLETE and first_seq is None or not 0 < seq < len(self.mission.items):
            seq = 1
        self.mode = MODE_AUTO
        self._run_from(seq)
        self.event("mode", mode="AUTO", seq=seq)
        log.info("fish %d: AUTO from item %d", self.id, seq)
        return M.MAV_RESULT_ACCEPTED

    def _run_from(self, seq: int) -> None:
        self.hold_until_s = None
        self.mission.current_seq = seq
        self.run = MissionRun.ACTIVE
        self.origin_ne = self.pose.ne
        self.send(telemetry.mission_current(self))

    def arm(self, armed: bool) -> int:
        if self.armed and not armed and self.mode == MODE_AUTO and self.run == MissionRun.ACTIVE:
            self.run = MissionRun.IDLE
            self.event("mission_ended", reason="disarmed", seq=self.mission.current_seq)
        if armed != self.armed:
            self.statustext("Arming motors" if armed else "Disarming motors")
            log.info("fish %d: %s", self.id, "armed" if armed else "disarmed")
        self.armed = armed
        return M.MAV_RESULT_ACCEPTED

    def mission_changed(self) -> None:
        """A new mission was accepted (or cleared): restart the run at item 1."""
        n = len(self.mission.items)
        swimming_one = self.mode == MODE_AUTO and self.run != MissionRun.IDLE
        if n < 2:
            self.mission.current_seq, self.run = 0, MissionRun.IDLE
            self.send(telemetry.mission_current(self))
        elif swimming_one:
            self._run_from(1)
        else:
            self.mission.current_seq = 1
            self.send(telemetry.mission_current(self))

    def set_current(self, seq: int) -> bool:
        """MISSION_SET_CURRENT / DO_SET_MISSION_CURRENT: jump to an item (0 means 1)."""
        seq = max(seq, 1)
        if seq >= len(self.mission.items):
            return False
        if self.mode == MODE_AUTO:
            self._run_from(seq)
        else:
            self.mission.current_seq = seq
            self.send(telemetry.mission_current(self))
        return True

    # ------------------------------------------------------------------
    # Telemetry
    # ------------------------------------------------------------------

    def telemetry(self, obstacles: Callable[[], np.ndarray]) -> None:
        """Queue the periodic messages due now; ``obstacles()`` gives the grid the sonar sees."""
        for msg_id in self.streams.due(self.t_s):
            msg = telemetry.build(self, msg_id, obstacles)
            if msg is not None:
                self.send(msg)

    # ------------------------------------------------------------------
    # Parameters
    # ------------------------------------------------------------------

    def _param_table(self) -> ParamTable:
        real, integer = M.MAV_PARAM_TYPE_REAL32, M.MAV_PARAM_TYPE_INT32
        return ParamTable([
            Param("SYSID_THISMAV", integer, lambda: self.id),
            Param("WPNAV_SPEED", real, lambda: self.guidance.cruise_mps * 100, self._set_speed_cms, 1.0, 2000.0),
            Param("WPNAV_RADIUS", real, lambda: self.guidance.acceptance_m * 100, self._set_radius_cm, 1.0, 10000.0),
            Param("ATC_RAT_YAW_MAX", real, lambda: self.guidance.turn_rate_dps, self._set_turn_rate, 1.0, 3600.0),
            Param("SHL_SONAR_RANGE", real, lambda: self.sonar.range_m),
            Param("SHL_SONAR_FOV", real, lambda: self.sonar.fov_deg),
            Param("SHL_SONAR_SECT", integer, lambda: self.sonar.sectors),
            Param("SHL_EKF_DELAY", real, lambda: self.sim.ekf_origin_delay_s),
        ])

    def _set_speed_cms(self, v: float) -> None:
        self.guidance.cruise_mps = v / 100

    def _set_radius_cm(self, v: float) -> None:
        self.guidance.acceptance_m = v / 100

    def _set_turn_rate(self, v: float) -> None:
        self.guidance.turn_rate_dps = v
