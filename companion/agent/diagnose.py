"""Why a fish does not get going, said once in one clear log line: no heartbeat, no position, AUTO refused.

A companion that waits in silence for a vehicle with the wrong system id, a
vehicle without a GPS fix, or one that keeps refusing AUTO looks hung. Each of
these is reported once per episode (and the companion keeps trying):

* no heartbeat of the fish's system id within `HEARTBEAT_WAIT_S`: what did
  arrive says why (another system id, bytes that are not MAVLink, nothing);
* a position still invalid after ``[companion] position_timeout_s``: which of
  fix and home is missing;
* AUTO still refused after ``[companion] auto_timeout_s``.

The wording is built by pure functions; `Diagnostics` decides when.
"""

from __future__ import annotations

from companion.agent import events as ev
from companion.agent.memory import FishMemory

HEARTBEAT_WAIT_S = 10.0  # monotonic seconds without a heartbeat of the fish before the companion says why


def _ids(ids: tuple[int, ...]) -> str:
    return ("system " if len(ids) == 1 else "systems ") + ", ".join(map(str, ids))


def heartbeat_diagnosis(fish: int, heard: ev.LinkHeard, waited_s: float) -> str:
    """Why no heartbeat of system ``fish`` arrived, from what did.

    >>> heartbeat_diagnosis(2, ev.LinkHeard("tcp:127.0.0.1:5770", 0, 0, (1,)), 10.0)
    "tcp:127.0.0.1:5770 sends heartbeats from system 1 only; set the vehicle's MAV_SYSID (SYSID_THISMAV before ArduPilot 4.7) to 2 or change the fish id; still trying"
    >>> heartbeat_diagnosis(2, ev.LinkHeard("udpin:0.0.0.0:14550", 0, 0, ()), 10.0)
    'no heartbeat on udpin:0.0.0.0:14550 within 10 s: nothing received (is the vehicle up, and is this its address and port?); still trying'
    """
    conn = heard.connection
    if heard.foreign_autopilots:
        return (f"{conn} sends heartbeats from {_ids(heard.foreign_autopilots)} only; set the vehicle's MAV_SYSID "
                f"(SYSID_THISMAV before ArduPilot 4.7) to {fish} or change the fish id; still trying")
    head = f"no heartbeat on {conn} within {waited_s:.0f} s"
    if heard.received:
        return (f"{head}: {heard.received} messages from system {fish} but no autopilot heartbeat among them "
                f"(a ground station or companion using system id {fish}?); still trying")
    if heard.bad_data:
        return (f"{head}: only data that is not MAVLink ({heard.bad_data} bad messages: a wrong baud rate, or not "
                f"the vehicle's MAVLink port?); still trying")
    return f"{head}: nothing received (is the vehicle up, and is this its address and port?); still trying"


def position_diagnosis(state, waited_s: float) -> str:
    """What keeps the position invalid (`companion.mavlink.vehicle_state.VehicleState` ``state``).

    >>> from companion.mavlink.vehicle_state import VehicleState
    >>> position_diagnosis(VehicleState(sysid=1), 60.0)[:100]
    'position still not valid after 60 s: no position fix (GLOBAL_POSITION_INT has lat = lon = 0) and no '
    """
    missing = []
    if state.position is None:
        missing.append("no position fix (GLOBAL_POSITION_INT has lat = lon = 0)")
    if state.home is None:
        missing.append("no HOME_POSITION")
    what = " and ".join(missing) or "positions stopped arriving"
    return (f"position still not valid after {waited_s:.0f} s: {what}; the vehicle's EKF has no origin (no GPS "
            f"fix; without GPS, set the EKF origin from the ground station); still waiting")


def auto_diagnosis(refused_s: float, error: str) -> str:
    """The line for AUTO refused for ``refused_s`` seconds, the vehicle's last answer in ``error``."""
    return (f"the vehicle has refused AUTO for {refused_s:.0f} s ({error}): ArduSub refuses AUTO without a good "
            f"position estimate (EKF) or a mission; its STATUSTEXT says why (companion -v, or a ground station); "
            f"planning again and retrying")


class Diagnostics:
    """When to say why a fish is not getting going: each episode once (see the module docstring)."""

    def __init__(self, mem: FishMemory, position_timeout_s: float, auto_timeout_s: float):
        self.mem = mem
        self.limits = {"heartbeat": HEARTBEAT_WAIT_S, "position": position_timeout_s}
        self.auto_timeout_s = auto_timeout_s
        self.reported: set[str] = set()  # the episodes already reported

    def on_connect_waiting(self, e: ev.ConnectWaiting) -> list:
        if e.waited_s < self.limits[e.phase] or e.phase in self.reported:
            return []
        self.reported.add(e.phase)
        if e.phase == "heartbeat":
            self.mem.log.warning("%s", heartbeat_diagnosis(self.mem.fish.id, e.heard, e.waited_s))
        else:
            self.mem.log.warning("%s", position_diagnosis(e.view.state, e.waited_s))
        return []

    def connected(self, phase: str) -> None:
        """The phase is over: a new episode of it is reported again."""
        self.reported.discard(phase)

    def on_start_failed(self, e: ev.StartPrepared | ev.MissionStarted) -> None:
        """A mission start that failed: AUTO refused is reported once until it is accepted, other steps always."""
        if e.failed_step != "AUTO":
            self.mem.log.error("could not start the mission (%s): %s", e.failed_step or "start", e.error)
        elif "AUTO" not in self.reported:
            self.reported.add("AUTO")
            self.mem.log.warning("%s", auto_diagnosis(self.auto_timeout_s, e.error))
        else:
            self.mem.log.info("AUTO still refused (%s); retrying", e.error)
