"""Consecutive mission uploads through a link that loses 30 % each way.

The emulator runs ``tests/data/link_loss30.toml`` ([link] loss = 0.3, seeded),
so every message in either direction is dropped with probability 0.3. A
`VehicleLink` uploads a different 20-waypoint mission again and again with the
protocol's own timeouts (nothing scaled), and after each upload downloads the
mission: it must be exactly the mission just sent, never a mix of the old and
the new one (a partial mission).

By default (CI) this runs `DEFAULT_UPLOADS` uploads; ``SHOAL_LONG=1`` runs
`LONG_UPLOADS`. The figures (count, median and p95 upload time, resends) are
printed; run with ``-s`` to see them::

    SHOAL_LONG=1 python -m pytest -s tests/test_lossy_uploads.py
"""

from __future__ import annotations

import os
import statistics
import time
from pathlib import Path

import pytest
from procs import ROOT, Proc, free_port_base, python_module

from companion.bench.core import nearest_rank
from companion.bench.upload import GRID
from companion.mavlink.link import VehicleLink
from companion.mavlink.mission import waypoint_items

pytestmark = pytest.mark.slow

LOSS30 = ROOT / "tests" / "data" / "link_loss30.toml"
DEFAULT_UPLOADS = 3
LONG_UPLOADS = 100
WAYPOINTS = 20
UPLOAD_TIMEOUT_S = 60.0
DOWNLOAD_TIMEOUT_S = 60.0


def uploads_wanted() -> int:
    return LONG_UPLOADS if os.environ.get("SHOAL_LONG") == "1" else DEFAULT_UPLOADS


def mission(n: int, home) -> list:
    """The n-th mission: 20 cell centres of the open 10 x 10 water, shifted by n so that each differs."""
    cells = [(1 + (i + n) % 8, 1 + (3 * (i // 8) + n) % 8) for i in range(WAYPOINTS)]
    return waypoint_items([GRID.cell_latlon(c) for c in cells], (home.lat, home.lon), depth_m=2.0 + 0.1 * (n % 10))


def test_consecutive_uploads_under_30_percent_loss_all_complete_and_none_is_partial(tmp_path: Path):
    count = uploads_wanted()
    base = free_port_base(1)
    args = python_module("sitl", "--scenario", str(LOSS30), "--base-port", str(base))
    times, resends, verified, download_s = [], [], 0, []
    with Proc(args, name="sitl") as proc:
        proc.wait_for("shoal-sitl ready", timeout_s=60.0)
        with VehicleLink(f"tcp:127.0.0.1:{base}", sysid=1) as lk:
            home = lk.wait_position(60.0).home
            for n in range(count):
                items = mission(n, home)
                result = lk.upload_mission(items, timeout_s=UPLOAD_TIMEOUT_S)
                assert (n, result.ok, result.error) == (n, True, None)
                t0 = time.monotonic()
                held = lk.download_mission(timeout_s=DOWNLOAD_TIMEOUT_S)
                download_s.append(time.monotonic() - t0)
                assert len(held) == len(items), f"upload {n}: vehicle holds {len(held)} items, sent {len(items)}"
                assert all(a.matches(b) for a, b in zip(items[1:], held[1:])), f"upload {n}: items differ"
                times.append(result.elapsed_s)
                resends.append(result.retries)
                verified += result.verified
            stats = lk.stats()
    print(
        f"\nlossy uploads (30 % loss each way, {WAYPOINTS} waypoints + home): {count}/{count} accepted and verified "
        f"by download; upload time median {statistics.median(times):.2f} s, p95 {nearest_rank(times, 95):.2f} s, "
        f"max {max(times):.2f} s; resends total {sum(resends)}, median {statistics.median(resends)}, "
        f"max {max(resends)}; {verified} settled by the verifying download; "
        f"download median {statistics.median(download_s):.2f} s; link bad_data {stats['bad_data']}"
    )
    assert sum(resends) > 0  # the loss was real
