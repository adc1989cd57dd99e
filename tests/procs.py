"""Real processes for integration tests: ephemeral ports, readiness by a printed line, always cleaned up."""

from __future__ import annotations

import os
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

# the ports the benchmarks use too (one copy); SITL's convention: fish i on base + 10 (i - 1)
from companion.demo import free_base as free_port_base
from companion.demo import free_port

ROOT = Path(__file__).resolve().parent.parent

__all__ = ["ROOT", "Proc", "free_port", "free_port_base", "python_module"]


class Proc:
    """A child process whose output lines are collected; `wait_for` polls them with a deadline."""

    def __init__(self, args: list[str], cwd: Path = ROOT, env: dict | None = None, name: str = ""):
        self.name = name or Path(args[1] if len(args) > 1 else args[0]).name
        full_env = dict(os.environ, PYTHONUNBUFFERED="1")
        full_env.update(env or {})
        self.popen = subprocess.Popen(
            args,
            cwd=cwd,
            env=full_env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            start_new_session=True,
        )
        self.lines: list[str] = []
        self._queue: queue.Queue[str] = queue.Queue()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.popen.stdout:
            self.lines.append(line.rstrip("\n"))
            self._queue.put(line)

    def wait_for(self, text: str, timeout_s: float = 60.0) -> str:
        """Block until an output line contains ``text``; raise with the output so far on timeout or exit."""
        deadline = time.monotonic() + timeout_s
        for line in self.lines:
            if text in line:
                return line
        while time.monotonic() < deadline:
            try:
                line = self._queue.get(timeout=0.1)
            except queue.Empty:
                if self.popen.poll() is not None and self._queue.empty():
                    break
                continue
            if text in line:
                return line
        raise AssertionError(
            f"{self.name}: {text!r} not seen within {timeout_s} s "
            f"(exit code {self.popen.poll()}); output:\n" + "\n".join(self.lines[-60:])
        )

    def wait_count(self, text: str, count: int, timeout_s: float = 60.0) -> None:
        """Block until ``count`` output lines contain ``text``; raise with the output so far on timeout."""
        deadline = time.monotonic() + timeout_s
        while sum(text in line for line in self.lines) < count:
            if time.monotonic() >= deadline:
                raise AssertionError(f"{self.name}: {text!r} seen {sum(text in ln for ln in self.lines)} times, "
                                     f"not {count}, within {timeout_s} s; output:\n" + "\n".join(self.lines[-60:]))
            time.sleep(0.1)

    def output(self) -> str:
        return "\n".join(self.lines)

    def stop(self, timeout_s: float = 10.0) -> int:
        """SIGTERM, then SIGKILL after ``timeout_s``; returns the exit code."""
        if self.popen.poll() is None:
            try:
                os.killpg(self.popen.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
            try:
                self.popen.wait(timeout_s)
            except subprocess.TimeoutExpired:
                os.killpg(self.popen.pid, signal.SIGKILL)
                self.popen.wait(5)
        self._reader.join(2)
        return self.popen.returncode

    def __enter__(self) -> Proc:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def python_module(module: str, *args: str) -> list[str]:
    return [sys.executable, "-m", module, *args]
