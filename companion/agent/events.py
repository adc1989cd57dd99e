"""What goes into a fish's decision core (events) and what comes out (actions).

Every event carries a `VehicleView`: what the link knew of the vehicle, and
both clocks, at the moment the event was made. The core reads no clock and
touches no socket: the executor (`companion.agent.executor`) reads the link,
makes the events, and turns the actions into MAVLink and Zenoh calls; an
action with an outcome (planning, an upload, a mode change) comes back as the
event named in its docstring.
"""

from __future__ import annotations

from dataclasses import dataclass

from companion.bus import Plan
from companion.grid import Cell
from companion.mavlink.mission import MissionItem


@dataclass(frozen=True)
class VehicleView:
    """The vehicle as the link knew it at one instant.

    ``mono_s`` is the companion's monotonic clock (debounce, rate limits,
    periods: operator-facing wall time); ``fleet_s`` the fleet clock, the
    vehicle's UNIX time (`FleetClock`), which plans are timed on and which runs
    at the emulator's speedup. ``state`` is the link's `VehicleState`; None
    fields in it mean not heard yet.
    """

    mono_s: float
    fleet_s: float | None
    state: object
    lost: bool = False
    clock_rate: float = 1.0


# ---- events ---------------------------------------------------------------


@dataclass(frozen=True)
class HeartbeatHeard:
    """The link is up: the vehicle's first heartbeat arrived."""

    view: VehicleView


@dataclass(frozen=True)
class PositionValid:
    """A valid position, home and the fleet clock are known: the fish may resume or plan."""

    view: VehicleView


@dataclass(frozen=True)
class ConnectWaiting:
    """Still connecting: no heartbeat of the fish's system id yet (``phase`` "heartbeat"), or no valid
    position yet ("position"), ``waited_s`` monotonic seconds into that phase. ``heard`` is what the
    link has received meanwhile (`LinkHeard`)."""

    view: VehicleView
    phase: str
    waited_s: float
    heard: LinkHeard


@dataclass(frozen=True)
class LinkHeard:
    """What a link has received: its connection, messages of the fish, bytes that did not parse, and
    the system ids of other autopilots heard on it."""

    connection: str
    received: int
    bad_data: int
    foreign_autopilots: tuple[int, ...]


@dataclass(frozen=True)
class LinkCheck:
    """Start of a tick: whether the vehicle is silent (``view.lost``)."""

    view: VehicleView


@dataclass(frozen=True)
class SonarReadings:
    """The OBSTACLE_DISTANCE readings (`ObstacleReading`) that arrived since the last tick."""

    view: VehicleView
    readings: tuple


@dataclass(frozen=True)
class PlanHeard:
    """Another fish's plan, newer than the one held (already in the fleet state); ``fresh``: just
    heard from the bus (not read again from the fleet state), so its age tells how late plans are heard."""

    view: VehicleView
    plan: Plan
    fresh: bool = False


@dataclass(frozen=True)
class PoseHeard:
    """Another fish's ``shoal.pose/1``, and when it arrived (``arrival_mono``, the companion's monotonic
    clock): its stamp against this fish's clock at arrival tells their clocks' offset (`companion.clocks`)."""

    view: VehicleView
    pose: dict
    arrival_mono: float


@dataclass(frozen=True)
class BusCheck:
    """What the bus brings: ``heard`` maps each fish of another process heard so far to the monotonic
    time it was last heard (`companion.busloss`)."""

    view: VehicleView
    heard: dict[int, float]


@dataclass(frozen=True)
class ObstaclesHeard:
    """Another fish's ``shoal.obstacles/1`` report."""

    view: VehicleView
    report: dict


@dataclass(frozen=True)
class ClockTick:
    """The tick's checks: start, progress, moving obstacles, the replan that is due."""

    view: VehicleView


@dataclass(frozen=True)
class PeriodicTick:
    """End of a tick: plan repeat, the fleet check, status and pose."""

    view: VehicleView


@dataclass(frozen=True)
class Planned:
    """Outcome of `PlanRoute`: the result (None: cannot plan) and whether moving obstacles were kept clear."""

    view: VehicleView
    start: Cell
    result: object
    round_moving: bool


@dataclass(frozen=True)
class Uploaded:
    """Outcome of `Upload` (an `UploadResult`: ok, error, elapsed_s, retries)."""

    view: VehicleView
    outcome: object


@dataclass(frozen=True)
class StartPrepared:
    """Outcome of `PrepareStart`; ``failed_step``: "arm" or "current item" when it failed (with
    ``error``); ``elapsed_s``: wall seconds it took."""

    view: VehicleView
    error: str | None
    failed_step: str = ""
    elapsed_s: float = 0.0


@dataclass(frozen=True)
class MissionStarted:
    """Outcome of `StartMission`; ``auto_set``: AUTO was accepted (the fish is no longer stopped);
    ``failed_step``: "AUTO" or "mission start" when it failed (with ``error``); ``elapsed_s``: wall
    seconds it took."""

    view: VehicleView
    error: str | None
    auto_set: bool
    failed_step: str = ""
    elapsed_s: float = 0.0


@dataclass(frozen=True)
class Stopped:
    """Outcome of `Stop`: None, or why POSHOLD was not accepted; ``elapsed_s``: wall seconds it took."""

    view: VehicleView
    action: Stop
    error: str | None
    elapsed_s: float = 0.0


@dataclass(frozen=True)
class GuardTripped:
    """The guard thread found the fish about to come too close to another and asked its vehicle for
    POSHOLD (`companion.agent.guard`); ``why`` names that fish."""

    view: VehicleView
    why: str


@dataclass(frozen=True)
class MissionDownloaded:
    """Outcome of `DownloadMission`: the vehicle's mission, or why it could not be read."""

    view: VehicleView
    items: tuple[MissionItem, ...]
    error: str | None


@dataclass(frozen=True)
class FenceDownloaded:
    """Outcome of `DownloadFence`: the vehicle's geofence items, or why they could not be read."""

    view: VehicleView
    items: tuple[MissionItem, ...]
    error: str | None


# ---- actions --------------------------------------------------------------


@dataclass(frozen=True)
class Stop:
    """Put the vehicle in POSHOLD (-> `Stopped`). ``observe_s``: watch this long (fleet s) before the
    replan; None for a fish that holds (no path), which replans when the map changes."""

    why: str
    observe_s: float | None


@dataclass(frozen=True)
class PlanRoute:
    """Plan from ``start`` round ``respected`` (-> `Planned`), leaving at fleet time ``t0`` (when the
    fish is expected to set off); `companion.agent.planning.plan_route`."""

    start: Cell
    goal: Cell
    t0: float
    respected: tuple[Plan, ...]
    keep_off: frozenset[Cell] = frozenset()  # cells right next to fish that stand still (`Guard.keep_off`)


@dataclass(frozen=True)
class Upload:
    """Upload a mission (-> `Uploaded`)."""

    items: tuple[MissionItem, ...]


@dataclass(frozen=True)
class PrepareStart:
    """Arm if asked and make item 1 current (-> `StartPrepared`): nothing that sets a stopped fish off."""

    arm: bool


@dataclass(frozen=True)
class StartMission:
    """AUTO (retried until ``auto_by``, monotonic) if asked, and start the mission (-> `MissionStarted`):
    a stopped fish sets off when AUTO is accepted."""

    set_auto: bool
    auto_by: float


@dataclass(frozen=True)
class DownloadMission:
    """Download the vehicle's mission (-> `MissionDownloaded`)."""

    timeout_s: float


@dataclass(frozen=True)
class DownloadFence:
    """Download the vehicle's geofence (``MAV_MISSION_TYPE_FENCE``; -> `FenceDownloaded`). ``meanwhile``:
    on a thread of its own while the fish goes on (its outcome comes at a later tick; none is started
    while one is under way), not on the fish's thread (the read before the first plan)."""

    timeout_s: float
    meanwhile: bool = False


@dataclass(frozen=True)
class PublishPlan:
    """Publish a plan: into the local fleet state and to the fish's siblings (unless a repeat), and onto the bus."""

    plan: Plan
    repeat: int = 0  # 0: a new plan; n: its n-th repeat


@dataclass(frozen=True)
class PublishPose:
    """A ``shoal.pose/1`` payload: into the local fleet state, onto the bus when ``to_bus``."""

    pose: dict
    to_bus: bool


@dataclass(frozen=True)
class PublishObstacles:
    """Cells this fish's sonar found blocked or free again, for the fleet."""

    blocked: frozenset[Cell]
    cleared: frozenset[Cell]


@dataclass(frozen=True)
class PublishStatus:
    """The agent's state and counters (the executor adds the stamp and the link's counters)."""

    state: str
    detail: str
    replans: int
    sonar_rejected: int
    sonar_skipped: int
    clock: dict | None = None  # this clock's offset to the fleet's and the fish that disagree (`ClockWatch`)
