"""The emulator's ground truth as an MCAP file (``shoal sitl --mcap FILE``), to open beside the monitor's.

Topics::

    /truth/<id>/pose   foxglove.LocationFix   where the fish really is (altitude = -depth), at ``log_hz``
    /truth/events      JSON                   collisions (``event`` "collision", cell, kind) and the
                                              other ground-truth events, as they happen

Each message is stamped with the fleet clock, the vehicles' UNIX time
(SYSTEM_TIME: the emulator's start time plus sim time), as the monitor stamps
its recording, so a run's truth and its plans line up in time. The SDK encodes
and writes in native code; a record costs microseconds per fish, beside the
physics step.
"""

from __future__ import annotations

import math
from pathlib import Path

import foxglove
from foxglove.channels import LocationFixChannel
from foxglove.messages import LocationFix, Timestamp

from companion.foxglove import json_channel, open_mcap

EVENT_JSON_SCHEMA = {"type": "object", "properties": {"t": {"type": "number"}, "event": {"type": "string"},
                                                 "fish": {"type": "integer"}}}


class McapTruth:
    """The ``--mcap`` file: truth records and events as `sitl.world.World` makes them."""

    def __init__(self, path: Path, unix_start_s: float, fish_ids):
        self.unix_start_s = unix_start_s
        self.ctx = foxglove.Context()
        self.writer = open_mcap(path, self.ctx)
        self.poses = {fid: LocationFixChannel(f"/truth/{fid}/pose", context=self.ctx) for fid in fish_ids}
        self.events = json_channel("/truth/events", "shoal.truth_event", EVENT_JSON_SCHEMA, self.ctx)

    def _stamp(self, t_s: float) -> tuple[Timestamp, int]:
        unix = self.unix_start_s + t_s
        return Timestamp.from_epoch_secs(unix), round(unix * 1e9)

    def pose(self, rec: dict) -> None:
        """One `sitl.world.World.truth` record."""
        ts, ns = self._stamp(rec["t"])
        self.poses[rec["fish"]].log(LocationFix(timestamp=ts, frame_id=f"truth{rec['fish']}", latitude=rec["lat"],
                                                longitude=rec["lon"], altitude=-rec["depth"],
                                                heading=math.radians(rec["heading"])), log_time=ns)

    def event(self, ev: dict) -> None:
        self.events.log(ev, log_time=self._stamp(ev["t"])[1])

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None
