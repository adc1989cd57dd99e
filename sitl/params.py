"""A small ArduPilot-style parameter table, because ground stations wait for parameters.

QGroundControl and MAVProxy call a vehicle connected only after PARAM_REQUEST_LIST
has been answered, so each fish serves a handful of real-looking parameters.
Each parameter reads and writes a value on the vehicle through a getter and an
optional setter (no setter: read-only, a PARAM_SET just echoes the value).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from companion.mavlink import mavlink


@dataclass(frozen=True)
class Param:
    """One parameter: name (<= 16 chars), MAV_PARAM_TYPE, accessors, and the range a set may take."""

    name: str
    type: int
    get: Callable[[], float]
    set: Callable[[float], None] | None = None
    lo: float = float("-inf")
    hi: float = float("inf")


class ParamTable:
    """Parameters by name and index, answering PARAM_REQUEST_LIST / _READ and PARAM_SET.

    >>> box = {"v": 80.0}
    >>> t = ParamTable([Param("WPNAV_SPEED", mavlink.MAV_PARAM_TYPE_REAL32, lambda: box["v"], lambda v: box.update(v=v), 1, 500)])
    >>> t.set("WPNAV_SPEED", 50.0).param_value, box["v"]
    (50.0, 50.0)
    >>> t.set("NO_SUCH", 1.0) is None
    True
    """

    def __init__(self, params: list[Param]):
        self.params = list(params)
        self.by_name = {p.name: i for i, p in enumerate(self.params)}

    def value(self, index: int) -> mavlink.MAVLink_param_value_message:
        p = self.params[index]
        return mavlink.MAVLink_param_value_message(
            p.name.encode(), float(p.get()), p.type, len(self.params), index
        )

    def all(self) -> list[mavlink.MAVLink_param_value_message]:
        return [self.value(i) for i in range(len(self.params))]

    def read(self, name: str, index: int) -> mavlink.MAVLink_param_value_message | None:
        """PARAM_REQUEST_READ: by index if ``index >= 0``, else by name; None if unknown."""
        if index >= 0:
            return self.value(index) if index < len(self.params) else None
        i = self.by_name.get(name)
        return None if i is None else self.value(i)

    def set(self, name: str, value: float) -> mavlink.MAVLink_param_value_message | None:
        """PARAM_SET: apply (clamped to the range) if writable; reply with the value now held."""
        i = self.by_name.get(name)
        if i is None:
            return None
        p = self.params[i]
        if p.set is not None and value == value:  # NaN is refused
            p.set(min(max(value, p.lo), p.hi))
        return self.value(i)
