"""What a watcher of the bus knows of the fleet, per fish: the latest plan, pose and status, and their counters.

`FleetView` is fed parsed bus messages (`companion.bus.Message`) and holds no
session; `shoal monitor` draws it as a table and a character map, and
`companion.foxglove` turns the same messages into Foxglove topics. A fish's
state is taken from whichever of its plan, pose and status arrived last, so a
monitor started after the fish set off shows a swimming fish as running at its
first pose, not at its next status.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

from companion import bus as busmod

# The agent state a plan status stands for (`companion.agent.memory.FishState` values).
PLAN_STATE = {"planned": "running", "reached": "reached", "no_path": "holding", "holding": "holding"}
# The link counters of a ``shoal.status/1`` payload that count bad input: bytes that do not parse,
# senders with another system id, values that cannot be true. Sent, received, reconnections and
# dropped sonar readings (a slow consumer) are not bad input.
REJECTED_LINK_COUNTERS = ("bad_data", "foreign_system", "bad_values")
COLUMNS = ("fish", "status", "seq", "length", "eta", "cell", "age", "rejected", "link")


def rejected_count(status: dict | None) -> int | None:
    """The input the fish's companion refused as bad: link counters plus malformed sonar messages.

    None before the fish's first status.

    >>> rejected_count({"link": {"bad_data": 3, "foreign_system": 2, "sent": 50}, "sonar_rejected": 1})
    6
    """
    if not status:
        return None
    link = status.get("link") or {}
    return sum(int(link.get(k, 0)) for k in REJECTED_LINK_COUNTERS) + int(status.get("sonar_rejected", 0))


@dataclass
class FishView:
    """One fish as heard on the bus; ``state`` from the latest of plan, pose and status."""

    fish: int
    plan: dict | None = None
    pose: dict | None = None
    status: dict | None = None
    alive: bool | None = None
    state: str = "-"
    updated: float = field(default_factory=time.monotonic)


class FleetView:
    """What the monitor has heard, per fish; fed from the bus inbox on one thread."""

    def __init__(self) -> None:
        self.fish: dict[int, FishView] = {}
        self.obstacles: set[tuple[int, int]] = set()
        self.messages = 0

    def apply(self, msg: busmod.Message) -> bool:
        """Take one message in; whether it changed what is known (an older plan seq does not)."""
        self.messages += 1
        v = self.fish.setdefault(msg.fish, FishView(msg.fish))
        v.updated = time.monotonic()
        d = msg.data
        if msg.topic == "alive":
            v.alive = d["alive"]
        elif msg.topic == "plan":
            if v.plan is not None and d["seq"] < v.plan["seq"]:
                return False
            v.plan = d
            v.state = PLAN_STATE.get(d["status"], v.state)
        elif msg.topic == "pose":
            v.pose = d
            v.state = d.get("state") or v.state
        elif msg.topic == "status":
            v.status = d
            v.state = d.get("state") or v.state
        elif msg.topic == "obstacles":
            self.obstacles.update(map(tuple, d.get("cells", [])))
            self.obstacles.difference_update(map(tuple, d.get("cleared", [])))
        return True

    def row(self, fid: int, now: float | None = None) -> tuple[str, ...]:
        """One fish's row of the table, as text, in `COLUMNS` order."""
        v = self.fish[fid]
        p, pose = v.plan or {}, v.pose or {}
        eta = "-"
        if p.get("times") and pose.get("stamp") is not None and p.get("status") == busmod.MOVING:
            eta = f"{max(0.0, p['times'][-1] - pose['stamp']):.0f}s"
        rejected = rejected_count(v.status)
        age = (time.monotonic() if now is None else now) - v.updated
        return (str(fid), v.state, str(p.get("seq", "-"))[-4:],
                f"{p['length_m']:.1f}m" if "length_m" in p else "-", eta,
                f"{pose['row']},{pose['col']}" if pose else "-", f"{age:.1f}s",
                "-" if rejected is None else str(rejected),
                "gone" if v.alive is False else pose.get("link", "-"))

    def rows(self, now: float | None = None) -> list[tuple[str, ...]]:
        return [self.row(fid, now) for fid in sorted(self.fish)]

    def footer(self, malformed: dict[str, int]) -> str:
        bad = sum(malformed.values())
        return f"messages {self.messages}, malformed {bad}" + (f" {malformed}" if bad else "")

    def char_map(self, rows: int, cols: int, chart=None) -> str:
        """``#`` charted, ``x`` reported obstacle, ``+`` planned cells, digits the fish."""
        g = [["#" if chart is not None and chart[r][c] else "." for c in range(cols)] for r in range(rows)]
        for r, c in self.obstacles:
            if 0 <= r < rows and 0 <= c < cols:
                g[r][c] = "x"
        for fid, v in sorted(self.fish.items()):
            for r, c in (v.plan or {}).get("cells", []):
                if 0 <= r < rows and 0 <= c < cols and g[r][c] == ".":
                    g[r][c] = "+"
            if v.pose:
                r, c = v.pose["row"], v.pose["col"]
                if 0 <= r < rows and 0 <= c < cols:
                    g[r][c] = str(fid % 10)
        return "\n".join("".join(row) for row in g)
