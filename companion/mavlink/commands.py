"""COMMAND_LONG to one vehicle: resends with rising ``confirmation``, COMMAND_ACK routing, mode changes.

One command runs at a time per link; the reader thread hands each COMMAND_ACK
to `CommandClient.on_ack`, which passes it to the command waiting for it.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable, Sequence
from contextlib import contextmanager

from companion.mavlink import AUTOPILOT_COMPONENT, MODE_POSHOLD, mavlink
from companion.mavlink.connection import Connection, LinkError
from companion.mavlink.mission import Endpoints
from companion.mavlink.telemetry import Telemetry

log = logging.getLogger(__name__)

COMMAND_TIMEOUT_S = 1.0
"""Wait for a COMMAND_ACK before resending the COMMAND_LONG."""
COMMAND_RETRIES = 5
"""COMMAND_LONG resends (with rising ``confirmation``) before giving up; the mission protocol's 5.

Six attempts still fail 0.51**6 ~ 2 % of the time on a link losing 30 % each
way; callers that must get through such a link pass more."""
MODE_RETRY_S = 1.0
"""Pause between attempts of `CommandClient.set_mode_until_accepted`."""


class CommandTimeout(LinkError):
    """No COMMAND_ACK for a command after all its retries."""


class CommandLinkLost(LinkError):
    """The link went silent (`LINK_LOST_S`) while a command waited for its COMMAND_ACK: no answer can come."""


class CommandSuperseded(LinkError):
    """A command that sets the vehicle off, not sent (again) because the vehicle was braked meanwhile
    (`CommandClient.setting_off`)."""


class CommandRejected(LinkError):
    """A COMMAND_ACK with a result other than MAV_RESULT_ACCEPTED; ``result`` holds it."""

    def __init__(self, fish: str, what: str, result: int):
        super().__init__(f"{fish}: {what} rejected with {mav_result_name(result)}")
        self.fish = fish
        self.what = what
        self.result = result


def mav_result_name(code: int) -> str:
    """The MAV_RESULT name of a COMMAND_ACK result.

    >>> mav_result_name(0), mav_result_name(4)
    ('MAV_RESULT_ACCEPTED', 'MAV_RESULT_FAILED')
    """
    entry = mavlink.enums["MAV_RESULT"].get(code)
    return entry.name if entry is not None else f"MAV_RESULT_{code}"


def command_name(command: int) -> str:
    """The MAV_CMD name of a command id.

    >>> command_name(400)
    'MAV_CMD_COMPONENT_ARM_DISARM'
    """
    entry = mavlink.enums["MAV_CMD"].get(command)
    return entry.name if entry is not None else f"MAV_CMD_{command}"


def command_long_msg(target_system: int, command: int, confirmation: int, p: Sequence[float]):
    """A COMMAND_LONG to the vehicle's autopilot; ``p`` holds all seven params."""
    return mavlink.MAVLink_command_long_message(
        target_system, AUTOPILOT_COMPONENT, command, confirmation, *p
    )


class CommandClient:
    """The commands of one link: COMMAND_LONG with retries, and the operations built on it.

    Parameters
    ----------
    name
        How errors name the vehicle.
    endpoints
        The vehicle's and the companion's ids; an ACK addressed to another system is not ours.
    conn
        The connection to send on; its ``closing`` ends mode retries.
    telemetry
        The state that confirms the legacy MISSION_SET_CURRENT.
    lost
        Whether the link counts as lost now; a command waits no longer for an answer then
        (`on_link_lost` wakes the one waiting when that happens).
    """

    def __init__(self, name: str, endpoints: Endpoints, conn: Connection, telemetry: Telemetry,
                 lost: Callable[[], bool] = lambda: False) -> None:
        self.name = name
        self.endpoints = endpoints
        self._conn = conn
        self._telemetry = telemetry
        self._lost = lost
        self._lock = threading.Lock()
        self._ack_inbox: tuple[int, queue.Queue] | None = None
        self.brakes = 0  # POSHOLDs asked for by `brake`, in all
        self._setting_off: int | None = None  # `brakes` when the setting off began, while it goes on

    def command_long(
        self, command: int, params: Sequence[float] = (), *, retries: int = COMMAND_RETRIES,
        timeout_s: float = COMMAND_TIMEOUT_S,
    ) -> int:  # fmt: skip
        """Send COMMAND_LONG (resending with rising ``confirmation``) and return the COMMAND_ACK result.

        MAV_RESULT_IN_PROGRESS extends the wait for the final result. On a link already lost the
        command is sent once (a vehicle that hears us but is not heard still gets it) and not waited
        for; a wait under way ends when the link goes lost: a stop must not hold the fish's thread
        for all its retries on a dead link while the link's loss waits to be handled.

        Raises
        ------
        CommandTimeout
            If no COMMAND_ACK arrives after ``retries`` resends.
        CommandLinkLost
            If the link is lost before an answer arrives.
        """
        p = [float(v) for v in params] + [0.0] * (7 - len(params))
        inbox: queue.Queue = queue.Queue()
        with self._lock:
            self._ack_inbox = (command, inbox)
            try:
                for confirmation in range(retries + 1):
                    self._check_not_braked(command)
                    self._conn.send(command_long_msg(self.endpoints.target_system, command, confirmation, p))
                    result = self._await_ack(inbox, timeout_s)
                    if result is not None:
                        return result
                    if self._lost():
                        raise CommandLinkLost(f"{self.name}: link lost while waiting for the COMMAND_ACK "
                                              f"for {command_name(command)}")
            finally:
                self._ack_inbox = None
        raise CommandTimeout(
            f"{self.name}: no COMMAND_ACK for {command_name(command)} after {retries + 1} attempts of {timeout_s} s"
        )

    @contextmanager
    def setting_off(self):
        """Around the commands that set the vehicle off (AUTO, the mission start): once `brake` has asked
        for POSHOLD, none of them is sent, nor sent again, until the block ends (`CommandSuperseded`).
        A resend of AUTO for want of an answer, a second after the guard braked the fish, set it off
        again into the fish it had braked for."""
        self._setting_off = self.brakes
        try:
            yield
        finally:
            self._setting_off = None

    def brake(self) -> None:
        """Ask for POSHOLD once, at once (`send_once`), and end a setting off under way."""
        self.brakes += 1
        self.send_once(mavlink.MAV_CMD_DO_SET_MODE, [mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MODE_POSHOLD])

    def _check_not_braked(self, command: int) -> None:
        since = self._setting_off
        if since is not None and self.brakes != since:
            raise CommandSuperseded(f"{self.name}: braked while setting off: {command_name(command)} not sent")

    def send_once(self, command: int, params: Sequence[float] = ()) -> None:
        """Send COMMAND_LONG once and wait for nothing (its COMMAND_ACK goes unread, or to a caller waiting
        for the same command, which it answers as well)."""
        p = [float(v) for v in params] + [0.0] * (7 - len(params))
        self._conn.send(command_long_msg(self.endpoints.target_system, command, 0, p))

    def on_ack(self, msg, now: float) -> None:
        """Handle a COMMAND_ACK (reader thread): hand it to the command waiting for it, if any."""
        waiting = self._ack_inbox
        if waiting is not None and waiting[0] == msg.command:
            if getattr(msg, "target_system", 0) in (0, self.endpoints.own_system):
                waiting[1].put(msg)
        elif msg.result != mavlink.MAV_RESULT_ACCEPTED:
            log.debug("%s: %s answered %s", self.name, command_name(msg.command), mav_result_name(msg.result))

    def on_link_lost(self) -> None:
        """The link has gone silent (reader thread): wake the command waiting, if any (`command_long`)."""
        waiting = self._ack_inbox
        if waiting is not None:
            waiting[1].put(None)

    def _await_ack(self, inbox: queue.Queue, timeout_s: float) -> int | None:
        """The result of the COMMAND_ACK that arrives within ``timeout_s``; None without one, and at once
        when the link is lost."""
        deadline = time.monotonic() + timeout_s
        while not self._lost():
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None
            try:
                ack = inbox.get(timeout=remaining)
            except queue.Empty:
                return None
            if ack is None:  # `on_link_lost`
                return None
            if ack.result != mavlink.MAV_RESULT_IN_PROGRESS:
                return ack.result
            deadline = time.monotonic() + timeout_s
        return None

    def _accepted(self, what: str, result: int) -> None:
        if result != mavlink.MAV_RESULT_ACCEPTED:
            raise CommandRejected(self.name, what, result)

    def arm(self, arm: bool = True) -> None:
        """Arm (or disarm) the vehicle; raise `CommandRejected` unless accepted."""
        what = "arm" if arm else "disarm"
        self._accepted(what, self.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, [1.0 if arm else 0.0]))

    def set_mode(self, custom_mode: int) -> None:
        """MAV_CMD_DO_SET_MODE with MAV_MODE_FLAG_CUSTOM_MODE_ENABLED; raise `CommandRejected` unless accepted."""
        result = self.command_long(
            mavlink.MAV_CMD_DO_SET_MODE, [mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, custom_mode]
        )
        self._accepted(f"mode {custom_mode}", result)

    def set_mode_until_accepted(self, custom_mode: int, timeout_s: float) -> int:
        """Ask for a mode every `MODE_RETRY_S` while the vehicle answers FAILED or TEMPORARILY_REJECTED.

        ArduSub refuses AUTO with MAV_RESULT_FAILED until its position estimate is
        ready. Returns the number of attempts made.

        Raises
        ------
        CommandRejected
            With the last refusal, if still refused after ``timeout_s``; at once for
            a permanent refusal (DENIED, UNSUPPORTED).
        CommandTimeout
            If the vehicle never answered.
        CommandLinkLost
            At once when the link is lost (`command_long`).
        """
        deadline = time.monotonic() + timeout_s
        attempts = 0
        while True:
            attempts += 1
            try:
                self.set_mode(custom_mode)
                return attempts
            except CommandRejected as exc:
                if exc.result not in (mavlink.MAV_RESULT_FAILED, mavlink.MAV_RESULT_TEMPORARILY_REJECTED):
                    raise
                if time.monotonic() + MODE_RETRY_S > deadline:
                    raise
            except CommandTimeout:
                if time.monotonic() + MODE_RETRY_S > deadline:
                    raise
            if self._conn.closing.wait(MODE_RETRY_S):
                raise LinkError(f"{self.name}: link closed while setting mode {custom_mode}")

    def start_mission(self) -> None:
        """MAV_CMD_MISSION_START from the first item; raise `CommandRejected` unless accepted."""
        self._accepted("mission start", self.command_long(mavlink.MAV_CMD_MISSION_START, [0, 0]))

    def set_current(self, seq: int, timeout_s: float = 2.0) -> None:
        """Make ``seq`` the current mission item.

        Uses MAV_CMD_DO_SET_MISSION_CURRENT; a vehicle that does not support it
        gets the legacy MISSION_SET_CURRENT, confirmed by MISSION_CURRENT.
        """
        result = self.command_long(mavlink.MAV_CMD_DO_SET_MISSION_CURRENT, [seq])
        if result != mavlink.MAV_RESULT_UNSUPPORTED:
            self._accepted(f"set current item {seq}", result)
            # a MISSION_CURRENT received before the acknowledgement may still name the old mission's item
            self._telemetry.update(mission_current=seq)
            return
        target = self.endpoints.target_system
        self._conn.send(mavlink.MAVLink_mission_set_current_message(target, AUTOPILOT_COMPONENT, seq))
        if not self._telemetry.wait_until(lambda s: s.mission_current == seq, timeout_s):
            raise LinkError(f"{self.name}: MISSION_CURRENT did not become {seq} within {timeout_s} s")
