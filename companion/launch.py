"""Child processes for whole-system runs: the emulator and companions on free loopback ports.

`shoal demo`, the benchmarks and the end-to-end tests all start ``python -m
sitl`` and ``python -m companion`` the same way, through `Launch`:

* each child's output (stdout and stderr) is read line by line, kept in
  memory and, if asked, written to a log file as it arrives;
* a child is ready when it prints its ready line (`SITL_READY`,
  `COMPANION_READY`); `Child.wait_for` waits for a line with a deadline and
  raises `LaunchError` with the child's last lines when it does not come;
* every child runs in its own session, and `Launch` stops them in reverse
  order of starting when the ``with`` block ends, normally or by an exception
  (a failed start, Ctrl-C, SIGTERM): a signal first, SIGKILL after a grace period.

Ports: `free_port` for one TCP port, `free_base` for the emulator's range
(fish i serves MAVLink on ``base + 10 (i - 1)``, ArduPilot SITL's convention).
`scenario_toml` and `fleet_toml` write the two config files of a run on such
ports.

Examples
--------
>>> scenario_toml(2, 3, [(1, (0, 0), 90.0)]).splitlines()[1:4]
['[grid]', 'rows = 2', 'cols = 3']
>>> fleet_toml("f", 2, 3, [(2, (1, 2))], base_port=5760, listen="tcp/127.0.0.1:7447").splitlines()[-2]
'connection = "tcp:127.0.0.1:5770"'
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterable, Sequence
from pathlib import Path

READY_TIMEOUT_S = 60.0
STOP_TIMEOUT_S = 10.0
KILL_TIMEOUT_S = 5.0
SITL_READY = "shoal-sitl ready"
COMPANION_READY = "companion ready"
ROUTER_READY = "shoal-router ready"
MONITOR_READY = "shoal monitor: watching"
TAIL_LINES = 40  # of a child's output in a LaunchError
ORIGIN = (33.8103, -118.3939)  # lat, lon of the north-west corner of the generated grids


class LaunchError(RuntimeError):
    """A child process did not print what it was waited for (it exited, or the deadline passed)."""


def free_port() -> int:
    """An ephemeral TCP port on loopback that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_base(count: int) -> int:
    """A base port with ``base + 10 i`` free for ``i < count`` (the emulator's port convention)."""
    for _ in range(200):
        base = free_port()
        if base + 10 * count > 65000:
            continue
        try:
            for i in range(count):
                with socket.socket() as s:
                    s.bind(("127.0.0.1", base + 10 * i))
            return base
        except OSError:
            continue
    raise LaunchError("no free port range for the emulator")


def python_module(module: str, *args: str) -> list[str]:
    """The command line of ``python -m module args`` with this interpreter."""
    return [sys.executable, "-m", module, *args]


class Child:
    """A child process whose output lines are collected (and logged to ``log_path`` if given).

    Parameters
    ----------
    name : str
        Names the child in errors.
    args : list of str
        The command line.
    log_path : Path, optional
        Receives every output line as it arrives (the file is created anew).
    cwd, env
        Working directory and extra environment variables (``PYTHONUNBUFFERED``
        is always set, so that ready lines arrive when they are printed).
    stop_signal : int
        Sent by `stop` to the child's process group before SIGKILL.
    """

    def __init__(self, name: str, args: Sequence[str], log_path: Path | None = None, *, cwd: Path | None = None,
                 env: dict | None = None, stop_signal: int = signal.SIGINT):
        self.name = name
        self.log_path = log_path
        self.stop_signal = stop_signal
        self.lines: list[str] = []
        self._changed = threading.Condition()
        self._log = open(log_path, "w", encoding="utf-8") if log_path is not None else None
        self.popen = subprocess.Popen(list(args), cwd=cwd, env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})},
                                      stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                      errors="replace", start_new_session=True)
        self._reader = threading.Thread(target=self._read, name=f"{name} output", daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.popen.stdout:
            if self._log is not None:
                self._log.write(line)
                self._log.flush()
            with self._changed:
                self.lines.append(line.rstrip("\n"))
                self._changed.notify_all()
        with self._changed:  # end of output: wake waiters so they see the exit
            self._changed.notify_all()

    def running(self) -> bool:
        return self.popen.poll() is None

    def wait_for(self, text: str, timeout_s: float = READY_TIMEOUT_S) -> str:
        """The first output line containing ``text``, waiting up to ``timeout_s`` for it.

        Raises
        ------
        LaunchError
            If the child's output ends or the deadline passes without such a line.
        """
        return self._wait(lambda: next((ln for ln in self.lines if text in ln), None), timeout_s,
                          f"{text!r} not seen")

    def wait_count(self, text: str, count: int, timeout_s: float = READY_TIMEOUT_S) -> None:
        """Wait until ``count`` output lines contain ``text``; `LaunchError` if they do not in time."""
        self._wait(lambda: sum(text in ln for ln in self.lines) >= count or None, timeout_s,
                   f"{text!r} not seen {count} times")

    def _wait(self, found, timeout_s: float, what: str):
        deadline = time.monotonic() + timeout_s
        exited_at = None
        with self._changed:
            while (hit := found()) is None:
                now = time.monotonic()
                if now >= deadline or not self._reader.is_alive():
                    break
                if self.popen.poll() is not None:
                    exited_at = exited_at or now
                    if now - exited_at > 1.0:  # exited, its output held open by a process it started
                        break
                self._changed.wait(min(deadline - now, 0.2))
        if hit is not None:
            return hit
        tail = "\n  ".join(self.lines[-TAIL_LINES:])
        raise LaunchError(f"{self.name}: {what} within {timeout_s:g} s (exit code {self.popen.poll()}); "
                          f"last lines:\n  {tail}")

    def output(self) -> str:
        return "\n".join(self.lines)

    def stop(self, timeout_s: float = STOP_TIMEOUT_S) -> int:
        """`stop_signal`, then SIGKILL after ``timeout_s``; the exit code. Stopping twice is harmless."""
        if self.popen.poll() is None:
            try:
                os.killpg(self.popen.pid, self.stop_signal)
            except ProcessLookupError:  # already gone, not yet reaped
                pass
            try:
                self.popen.wait(timeout_s)
            except subprocess.TimeoutExpired:
                os.killpg(self.popen.pid, signal.SIGKILL)
                self.popen.wait(KILL_TIMEOUT_S)
        self._reader.join(2.0)
        if self._log is not None and not self._reader.is_alive():
            self._log.close()
        return self.popen.returncode

    def kill(self, timeout_s: float = KILL_TIMEOUT_S) -> int:
        """SIGKILL to the child's process group, as a crash or a power cut: no clean shutdown; the exit code."""
        os.killpg(self.popen.pid, signal.SIGKILL)
        return self.popen.wait(timeout_s)

    def __enter__(self) -> Child:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


class Launch:
    """The child processes of one run; the ``with`` block's end stops them in reverse order of starting.

    Parameters
    ----------
    cwd : Path, optional
        Working directory of every child.
    stop_signal : int
        The signal each child gets first when stopped.
    """

    def __init__(self, *, cwd: Path | None = None, stop_signal: int = signal.SIGINT):
        self.cwd = cwd
        self.stop_signal = stop_signal
        self.children: list[Child] = []

    def start(self, name: str, args: Sequence[str], log_path: Path | None = None, *, ready: str | None = None,
              timeout_s: float = READY_TIMEOUT_S, env: dict | None = None) -> Child:
        """Start a child; with ``ready``, wait for that line (`LaunchError` if it does not come in time)."""
        child = Child(name, args, log_path, cwd=self.cwd, env=env, stop_signal=self.stop_signal)
        self.children.append(child)
        if ready is not None:
            child.wait_for(ready, timeout_s)
        return child

    def emulator(self, scenario: Path | str, *, base_port: int | None = None, speedup: float | None = None,
                 summary: Path | None = None, truth_log: Path | None = None, log_path: Path | None = None,
                 name: str = "emulator", env: dict | None = None, mcap: Path | None = None) -> Child:
        """``python -m sitl`` on ``scenario``, ready when it prints `SITL_READY`."""
        args = ["--scenario", str(scenario)] + _options(("--base-port", base_port), ("--speedup", speedup),
                                                        ("--summary", summary), ("--log", truth_log),
                                                        ("--mcap", mcap))
        return self.start(name, python_module("sitl", *args), log_path, ready=SITL_READY, env=env)

    def companion(self, config: Path | str, *, fish: Iterable[int] = (), log_path: Path | None = None,
                  name: str = "companion", ready: str | None = COMPANION_READY) -> Child:
        """``python -m companion`` for ``config`` (only ``fish`` if given), waiting for ``ready`` if not None."""
        fish = [str(f) for f in fish]
        args = ["--config", str(config)] + (["--fish", *fish] if fish else [])
        return self.start(name, python_module("companion", *args), log_path, ready=ready)

    def router(self, listen: str, *, connect: Iterable[str] = (), log_path: Path | None = None,
               name: str = "router") -> Child:
        """``shoal router`` listening on ``listen`` (linked to the routers at ``connect``), ready when it says so."""
        args = ["--listen", listen] + [a for c in connect for a in ("--connect", c)]
        return self.start(name, python_module("companion.cli", "router", *args), log_path, ready=ROUTER_READY)

    def monitor(self, config: Path | str, *, mcap: Path | None = None, foxglove: str | None = None,
                log_path: Path | None = None, name: str = "monitor") -> Child:
        """``python -m companion.monitor`` for ``config``, recording to ``mcap`` and/or serving on
        ``foxglove`` (``HOST:PORT``); ready when it says so (`MONITOR_READY`)."""
        args = ["--config", str(config)] + _options(("--mcap", mcap), ("--foxglove", foxglove))
        return self.start(name, python_module("companion.monitor", *args), log_path, ready=MONITOR_READY)

    def exited(self) -> list[Child]:
        """The children that are no longer running."""
        return [c for c in self.children if not c.running()]

    def stop(self) -> None:
        for child in reversed(self.children):
            child.stop()

    def __enter__(self) -> Launch:
        # a run ended by SIGTERM (`kill`, a CI job's timeout) stops its children as Ctrl-C does: by
        # default the signal ends the process at once, and the emulator and companions ran on
        self._term = None
        if threading.current_thread() is threading.main_thread():
            self._term = signal.signal(signal.SIGTERM, _terminated)
        return self

    def __exit__(self, *exc) -> None:
        try:
            self.stop()
        finally:
            if self._term is not None:
                signal.signal(signal.SIGTERM, self._term)


def _terminated(signum, frame) -> None:
    raise SystemExit(128 + signum)


def _options(*pairs: tuple[str, object]) -> list[str]:
    """``[flag, str(value), ...]`` for the pairs whose value is not None."""
    return [s for flag, value in pairs if value is not None for s in (flag, str(value))]


def grid_toml(rows: int, cols: int) -> str:
    """The ``[grid]`` table of a generated run: 1 m cells at `ORIGIN`, 2 m deep."""
    return (f"\n[grid]\nrows = {rows}\ncols = {cols}\ncell_m = 1.0\norigin = [{ORIGIN[0]}, {ORIGIN[1]}]\n"
            "depth_m = 2.0\n")


def scenario_toml(rows: int, cols: int, fish: Iterable[tuple[int, tuple[int, int], float]], extra: str = "") -> str:
    """An emulator scenario: fish ``(id, start, heading_deg)``, ``extra`` tables, an EKF origin after 1 s."""
    text = grid_toml(rows, cols) + extra
    for fid, start, heading in fish:
        text += f"\n[[fish]]\nid = {fid}\nstart = [{start[0]}, {start[1]}]\nheading_deg = {heading}\n"
    return text + "\n[sim]\nekf_origin_delay_s = 1.0\n"


def fleet_toml(fleet: str, rows: int, cols: int, fish: Iterable[tuple[int, tuple[int, int]]], base_port: int,
               listen: str, connect: Sequence[str] = (), chart: Path | None = None, planner: str = "",
               mode: str = "peer") -> str:
    """A fleet config: fish ``(id, goal)``, fish i's vehicle on ``base_port + 10 (i - 1)``, Zenoh on ``listen``.

    ``planner`` is a ``[planner]`` table as text (empty: the defaults); ``mode`` "client": a client of the
    routers at ``connect``, listening on nothing (``listen`` unused).
    """
    text = f'fleet = "{fleet}"\n' + grid_toml(rows, cols)
    if chart is not None:
        text += f'chart = "{chart}"\n'
    if planner:
        text += "\n" + planner
    listening = json.dumps([] if mode == "client" else [listen])
    text += f'\n[zenoh]\nmode = "{mode}"\nlisten = {listening}\nconnect = {json.dumps(list(connect))}\n'
    for fid, goal in fish:
        text += (f'\n[[fish]]\nid = {fid}\nconnection = "tcp:127.0.0.1:{base_port + 10 * (fid - 1)}"\n'
                 f"goal = [{goal[0]}, {goal[1]}]\n")
    return text
