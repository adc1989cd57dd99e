"""Fleet pictures (matplotlib, Agg): the demo's trajectories over the map, the monitor's snapshot.

Never imported by the daemon: only `shoal demo` and `shoal monitor --png` use it.
"""

from __future__ import annotations

import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def _base(ax, chart: np.ndarray, title: str) -> None:
    rows, cols = chart.shape
    ax.imshow(chart, cmap="Greys", vmin=0, vmax=1.6, origin="upper",
              extent=(-0.5, cols - 0.5, rows - 0.5, -0.5), interpolation="nearest")
    ax.set_xticks(np.arange(-0.5, cols, 1), minor=True)
    ax.set_yticks(np.arange(-0.5, rows, 1), minor=True)
    ax.grid(which="minor", color="#dddddd", linewidth=0.3)
    ax.tick_params(which="minor", length=0)
    ax.set_xlabel("col (east)")
    ax.set_ylabel("row (south)")
    ax.set_title(title)


def plot_demo(chart: np.ndarray, uncharted: np.ndarray, moving_tracks: list[list[tuple[int, int]]],
              tracks: dict[int, list[tuple[float, float]]], starts: dict[int, tuple[int, int]],
              goals: dict[int, tuple[int, int]], out: Path, title: str, plans: dict | None = None) -> Path:
    """Every fish's swum track (fractional row, col) over charted, uncharted and moving obstacles; with
    ``plans``, each fish's last planned line (dashed)."""
    fig, ax = plt.subplots(figsize=(8, 8))
    _base(ax, chart, title)
    ur, uc = np.nonzero(uncharted)
    ax.scatter(uc, ur, marker="s", s=70, c="#d9822b", label="uncharted (found by sonar)", zorder=2)
    for i, mt in enumerate(moving_tracks):
        pts = np.array(mt + mt[:1], float)
        ax.plot(pts[:, 1], pts[:, 0], ls=":", c="#8e44ad", lw=2, label="moving obstacle track" if i == 0 else None)
    colours = plt.cm.tab10.colors
    for k, fid in enumerate(sorted(tracks)):
        col = colours[k % len(colours)]
        pts = np.array(tracks[fid], float)
        if len(pts):
            ax.plot(pts[:, 1], pts[:, 0], c=col, lw=2.2, label=f"fish {fid}", zorder=3)
        if plans and plans.get(fid):
            pl = np.array(plans[fid], float)
            ax.plot(pl[:, 1], pl[:, 0], c=col, lw=1.2, ls="--", zorder=3,
                    label="last plan of each fish (dashed)" if k == 0 else None)
        if fid in starts:
            ax.plot(starts[fid][1], starts[fid][0], "o", ms=10, mfc="white", mec=col, mew=2.5, zorder=4)
        if fid in goals:
            ax.plot(goals[fid][1], goals[fid][0], "*", ms=16, c=col, mec="k", zorder=4)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.07), ncol=3, fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def tracks_from_log(log_path: Path, cell_m: float) -> dict[int, list[tuple[float, float]]]:
    """Every fish's (row, col) from the emulator's ground-truth log, in plot coordinates (cell centres on integers)."""
    tracks: dict[int, list[tuple[float, float]]] = {}
    with open(log_path, encoding="utf-8") as f:
        for line in f:
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue  # a line cut short by a crash
            if "fish" in rec and "north" in rec and "event" not in rec:
                tracks.setdefault(int(rec["fish"]), []).append(
                    (-rec["north"] / cell_m - 0.5, rec["east"] / cell_m - 0.5))
    return tracks


def plot_fleet_snapshot(view, cfg, out) -> Path:
    """The monitor's picture: chart, reported obstacles, each fish's latest plan and position."""
    chart = cfg.chart_grid().astype(float) if cfg.chart else np.zeros(cfg.grid.shape)
    fig, ax = plt.subplots(figsize=(7, 7))
    _base(ax, chart, f"fleet {cfg.fleet}")
    if view.obstacles:
        ob = np.array(sorted(view.obstacles))
        ax.scatter(ob[:, 1], ob[:, 0], marker="s", s=50, c="#d9822b", label="reported obstacles")
    for k, fid in enumerate(sorted(view.fish)):
        v = view.fish[fid]
        col = plt.cm.tab10.colors[k % 10]
        cells = np.array((v.plan or {}).get("cells", []), float)
        if len(cells):
            ax.plot(cells[:, 1], cells[:, 0], c=col, lw=2, label=f"fish {fid} plan {v.plan['seq']}")
        if v.pose:
            ax.plot(v.pose["col"], v.pose["row"], "o", c=col, ms=9, mec="k")
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return Path(out)


def read_recording(path: Path, spec):
    """Every fish's recorded poses, its last planned line and the last chart from a ``shoal monitor --mcap`` file.

    Returns ``(tracks, plans, occupancy)``: per fish, (row, col) in plot
    coordinates (cell centres on integers), from ``/fish/<id>/pose``
    (foxglove.LocationFix) and the last LineString of ``/fish/<id>/plan``
    (foxglove.GeoJSON); the last ``/chart`` (foxglove.Grid) occupancy as a
    (rows, cols) array, row 0 north (`companion.foxglove.occupancy`), or None.
    """
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    def rc(lat: float, lon: float) -> tuple[float, float]:
        r, c = spec.ne_to_rc(*spec.latlon_to_ne(lat, lon))
        return r - 0.5, c - 0.5

    tracks: dict[int, list] = {}
    plans: dict[int, list] = {}
    occupancy = None
    decoders = DecoderFactory()
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(log_time_order=True):
            parts = channel.topic.split("/")  # /fish/<id>/<topic>
            if channel.topic == "/chart":
                grid = decoders.decoder_for(channel.message_encoding, schema)(message.data)
                cells = np.frombuffer(grid.data, np.uint8).reshape(-1, grid.column_count, grid.cell_stride)
                occupancy = cells[::-1, :, 0]  # the occupancy field comes first; the Grid's rows run south first
            if len(parts) != 4 or parts[1] != "fish" or not parts[2].isdigit() or parts[3] not in ("pose", "plan"):
                continue
            fid = int(parts[2])
            msg = decoders.decoder_for(channel.message_encoding, schema)(message.data)
            if parts[3] == "pose":
                tracks.setdefault(fid, []).append(rc(msg.latitude, msg.longitude))
            elif parts[3] == "plan":
                lines = [f for f in json.loads(msg.geojson)["features"] if f["geometry"]["type"] == "LineString"]
                if lines:
                    plans[fid] = [rc(lat, lon) for lon, lat in lines[-1]["geometry"]["coordinates"]]
    return tracks, plans, occupancy
