"""The MAVLink mission protocol, ground (companion) side, as sans-IO state machines.

`MissionUpload` and `MissionDownload` never touch a socket. They are driven by
three calls, each returning the MAVLink messages to send:

* ``start(now)``: begin the transfer;
* ``on_message(msg, now)``: a message arrived from the vehicle;
* ``poll(now)``: time passed (resends, retries and give-up are driven by it).

``done``, ``ok`` and ``error`` (a ``MAV_MISSION_RESULT`` name or ``"timeout"``)
tell the outcome. `companion.mavlink.link.VehicleLink` feeds them from its reader
thread; the tests feed them from a scripted vehicle.

The parts, each importable from here:

* `companion.mavlink.mission.protocol`: the timeouts and retries (how shoal
  reads the protocol's recommended values), `Endpoints`, the result names;
* `companion.mavlink.mission.items`: `MissionItem` and `waypoint_items`;
* `companion.mavlink.mission.upload`: `MissionUpload` and the ArduPilot
  behaviour it copes with;
* `companion.mavlink.mission.download`: `MissionDownload`.
"""

from __future__ import annotations

from companion.mavlink.mission.download import DownloadState, MissionDownload
from companion.mavlink.mission.items import MissionItem, waypoint_items
from companion.mavlink.mission.protocol import (
    COUNT_RESEND_S,
    COUNT_TIMEOUT_S,
    GCS_SYSTEM,
    ITEM_TIMEOUT_S,
    MAX_RETRIES,
    MISSION_TYPE,
    Endpoints,
    MissionDownloadError,
    MissionUploadError,
    result_name,
)
from companion.mavlink.mission.upload import MissionUpload, UploadResult, UploadState

__all__ = [
    "COUNT_RESEND_S", "COUNT_TIMEOUT_S", "GCS_SYSTEM", "ITEM_TIMEOUT_S", "MAX_RETRIES", "MISSION_TYPE",
    "DownloadState", "Endpoints", "MissionDownload", "MissionDownloadError", "MissionItem", "MissionUpload",
    "MissionUploadError", "UploadResult", "UploadState", "result_name", "waypoint_items",
]  # fmt: skip
