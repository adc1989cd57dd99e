"""Real processes for the tests, on `companion.launch`: ephemeral ports, readiness by a printed line, cleanup.

`Proc` is a `companion.launch.Child` run from the repository's root and
stopped with SIGTERM; `launch` gives a `companion.launch.Launch` with the
same settings for tests that start the emulator and companions together.
"""

from __future__ import annotations

import signal
from pathlib import Path

from companion.launch import Child, Launch, free_port, python_module
from companion.launch import free_base as free_port_base

ROOT = Path(__file__).resolve().parent.parent

__all__ = ["ROOT", "Proc", "free_port", "free_port_base", "launch", "python_module"]


class Proc(Child):
    """A child process from the repository's root, named after its module unless ``name`` is given."""

    def __init__(self, args: list[str], cwd: Path = ROOT, env: dict | None = None, name: str = ""):
        super().__init__(name or Path(args[1] if len(args) > 1 else args[0]).name, args, cwd=cwd, env=env,
                         stop_signal=signal.SIGTERM)


def launch() -> Launch:
    """The processes of one test, from the repository's root, stopped with SIGTERM at the ``with`` block's end."""
    return Launch(cwd=ROOT, stop_signal=signal.SIGTERM)
