"""Mission transfers over a live link: the sans-IO machines of `companion.mavlink.mission`, driven.

One transfer runs at a time per link. The reader thread hands every
mission-protocol message to `MissionClient.deliver`, which feeds it to the
machine and sends what it answers at once; the thread that asked for the
transfer drives the machine's timers and waits for the end. Answering on the
reader thread saves a hand-over between threads per item: in a companion of 64
fish, each thread waits its turn for the interpreter, and an upload of 40 items
took seconds, while the fish swam its old mission.

The reader never waits for the machine, though: one reader thread serves
several links, and a transfer's own thread that holds the machine (its timers)
while it waits its turn for the interpreter would hold up every one of them.
A message that finds the machine taken is left in an inbox, in order, and the
transfer's thread is woken to feed it to the machine.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Sequence

from companion.mavlink import mavlink
from companion.mavlink.connection import Connection, LinkError
from companion.mavlink.mission import (
    MISSION_TYPE,
    Endpoints,
    MissionDownload,
    MissionDownloadError,
    MissionItem,
    MissionUpload,
    MissionUploadError,
    UploadResult,
)

log = logging.getLogger(__name__)

TRANSFER_POLL_S = 0.25
"""Longest a transfer's thread sleeps between its machine's timers (it notices a closed link then): it
wakes for a timer due, for a message left for it and for the transfer's end. A tick of 20 ms was
fifty wake-ups a second per transfer, each a wait for the interpreter, with a score of uploads at a
time in a 64-fish companion."""
TRANSFER_MIN_WAIT_S = 0.005
MISSION_MESSAGES = frozenset(
    {"MISSION_REQUEST", "MISSION_REQUEST_INT", "MISSION_ACK", "MISSION_COUNT", "MISSION_ITEM", "MISSION_ITEM_INT"}
)
"""The messages `MissionClient.deliver` takes from the reader."""


class MissionClient:
    """Uploads and downloads for one link.

    Parameters
    ----------
    name
        How errors and logs name the vehicle.
    endpoints
        The vehicle's and the companion's ids, for the state machines.
    conn
        The connection to send on; a transfer ends with `LinkError` when it closes.
    """

    def __init__(self, name: str, endpoints: Endpoints, conn: Connection) -> None:
        self.name = name
        self.endpoints = endpoints
        self._conn = conn
        self._lock = threading.Lock()  # one transfer at a time
        self._step = threading.Lock()  # one thread drives the machine at a time
        self._inbox: collections.deque = collections.deque()  # (message, time) not yet fed to the machine
        self._machine = None  # the transfer running, if any
        self._wake = threading.Event()  # the transfer's thread has something to do (`_run`)

    def deliver(self, msg, now: float) -> None:
        """Feed a mission-protocol message (reader thread) to the transfer running, if any, and send
        its answer; left for the thread that holds the machine if it is taken (`_feed`)."""
        self._inbox.append((msg, now))
        while self._inbox:
            if not self._step.acquire(blocking=False):
                self._wake.set()  # the holder may have emptied the inbox already
                return
            try:
                self._feed()
            finally:
                self._step.release()
            # a message put in after the inbox was found empty and before the release is seen here

    def _feed(self) -> None:
        """The inbox into the machine, in order (with ``_step`` held)."""
        while self._inbox:
            msg, now = self._inbox.popleft()
            machine = self._machine
            if machine is None or machine.done:
                continue
            self._send(machine.on_message(msg, now))
            if machine.done:
                self._wake.set()

    def _send(self, msgs) -> None:
        """Send a machine's answer; a closed link ends the transfer (the waiting thread raises)."""
        try:
            self._conn.send_all(msgs)
        except LinkError:
            self._wake.set()

    def upload(self, items: Sequence[MissionItem], timeout_s: float, mission_type: int = MISSION_TYPE) -> UploadResult:
        """Upload a whole mission (seq 0 first), or the items of ``mission_type``, with `MissionUpload`; block
        until it ends.

        Returns the outcome rather than raising for a refused or timed-out upload
        (``UploadResult.ok``, ``error``); `check` turns it into an exception.

        Raises
        ------
        LinkError
            If the link is closed.
        """
        machine = MissionUpload(items, self.endpoints, mission_type)
        start = time.monotonic()
        self._run(machine, timeout_s)
        error = machine.error if machine.done else "timeout"
        result = UploadResult(
            ok=machine.ok, error=None if machine.ok else error, elapsed_s=time.monotonic() - start,
            retries=machine.resends, verified=machine.verified,
        )  # fmt: skip
        log.info("%s: upload of %d %s items %s in %.3f s (%d resends)", self.name, len(items), _kind(mission_type),
                 "accepted" if result.ok else f"failed ({result.error})", result.elapsed_s, result.retries)  # fmt: skip
        return result

    def check(self, result: UploadResult) -> UploadResult:
        """``result`` if it is ok; otherwise raise `MissionUploadError` naming the fish and the error."""
        if not result.ok:
            raise MissionUploadError(f"{self.name}: mission upload failed: {result.error} after {result.elapsed_s:.2f} s")
        return result

    def download(self, timeout_s: float, mission_type: int = MISSION_TYPE) -> list[MissionItem]:
        """Download the vehicle's mission (or the items of ``mission_type``) with `MissionDownload`.

        Raises
        ------
        MissionDownloadError
            If the vehicle refuses or does not answer in time.
        """
        machine = MissionDownload(self.endpoints, mission_type)
        self._run(machine, timeout_s)
        if not machine.ok:
            error = machine.error if machine.done else "timeout"
            raise MissionDownloadError(f"{self.name}: {_kind(mission_type)} download failed: {error}")
        return machine.items

    def _run(self, machine, timeout_s: float) -> None:
        """Drive a mission state machine until done or timeout: its timers here, the messages the reader
        routes here on the reader's thread (`deliver`)."""
        with self._lock:
            start = time.monotonic()
            self._wake.clear()
            with self._step:
                self._inbox.clear()  # answers to an earlier transfer
                self._conn.send_all(machine.start(start))
                self._machine = machine
            try:
                while not machine.done:
                    now = time.monotonic()
                    if self._conn.closing.is_set():
                        raise LinkError(f"{self.name}: link closed during a mission transfer")
                    if now - start >= timeout_s:
                        return
                    # at least a few ms: a timer the machine left in the past does not spin the thread
                    due = min(machine.next_due(), start + timeout_s, now + TRANSFER_POLL_S)
                    self._wake.wait(max(TRANSFER_MIN_WAIT_S, due - now))
                    self._wake.clear()  # what woke it is taken in below, with the machine held
                    with self._step:
                        self._feed()
                        if not machine.done:
                            self._send(machine.poll(time.monotonic()))
                        self._feed()
            finally:
                with self._step:
                    self._machine = None


_KINDS = {MISSION_TYPE: "mission", mavlink.MAV_MISSION_TYPE_FENCE: "fence", mavlink.MAV_MISSION_TYPE_RALLY: "rally"}


def _kind(mission_type: int) -> str:
    """What logs and errors call a transfer of ``mission_type``."""
    return _KINDS.get(mission_type, f"mission type {mission_type}")
