"""The bus with the compact forms: a companion hears both forms of plans and poses, and on a thin link
publishes the compact ones (`companion.compact`) beside the JSON ones.

Compact payloads are decoded into the messages of the JSON topics, so that every reader takes either
form.
"""

from __future__ import annotations

import logging
import time

import zenoh

from companion.bus import Bus, Message, PayloadError, Plan, parse_key
from companion.compact import ENCODING, TOPICS, decode_plan, decode_pose, encode_plan, encode_pose
from companion.grid import GridSpec

# A new plan goes out compact once more, 2 s later, when a fish joined the bus within `JOINED_WINDOW_S`
# before: a put reaches only the subscribers whose declarations the session already has, and those of a
# session that just opened or linked may come after its liveliness token. Otherwise no repeat on a thin
# link: companions ask a fish that joins for its plan, and the session that opens queries the fleet's.
COMPACT_REPEATS = 1
JOINED_WINDOW_S = 5.0

log = logging.getLogger(__name__)

class ThinBus(Bus):
    """A `Bus` that also reads the compact topics into the same messages (a companion hears both forms),
    and with ``write`` (``[zenoh] plan_encoding = "compact"``) publishes plans and poses compact too,
    beside the JSON ones that local subscribers read (see docs/interfaces.md for keeping those off a
    thin link).

    ``spec`` is the fleet's grid: a compact plan is rebuilt on it, and refused where it runs off it.
    """

    queried = ("plan", "cplan")

    def __init__(self, session, fleet: str, spec: GridSpec, fleet_key: bytes | None = None, write: bool = False):
        self.spec, self.write = spec, write
        self.served = ("plan", "cplan") if write else ("plan",)
        self._joined_s = float("-inf")  # monotonic s of the latest liveliness token that appeared
        super().__init__(session, fleet, fleet_key)

    def publish(self, topic: str, d: dict) -> None:
        super().publish(topic, d)
        if topic == "pose" and self.write:
            self._put(d["fish"], "cpose", encode_pose(d, self.spec), ENCODING)

    def publish_plan(self, plan: Plan, repeat: int = 0) -> None:
        super().publish_plan(plan, repeat)
        if repeat > 0 and (repeat > COMPACT_REPEATS or time.monotonic() - self._joined_s > JOINED_WINDOW_S):
            return
        if self.write:
            try:
                data = encode_plan(plan, self.fleet_key)
            except ValueError as exc:  # not quantized (not one of the companion's own): the JSON form went out
                log.error("%s", exc)
                return
            self._put(plan.fish, "cplan", data, ENCODING)

    def _on_alive(self, sample) -> None:
        super()._on_alive(sample)
        if sample.kind == zenoh.SampleKind.PUT:
            self._joined_s = time.monotonic()

    def _parse(self, k: str, payload: bytes) -> Message | None:
        parsed = parse_key(k)
        if parsed is None or parsed[2] not in TOPICS:
            return super()._parse(k, payload)
        _, fish, topic = parsed  # the subscriptions and queries are on this fleet's keys only
        try:
            if topic == "cplan":
                return Message("plan", fish, decode_plan(payload, self.fleet, fish, self.spec, self.fleet_key).payload())
            return Message("pose", fish, decode_pose(payload, self.fleet, fish, self.spec))
        except PayloadError as exc:
            self.reject(TOPICS[topic], f"{k}: {exc}")
            return None
