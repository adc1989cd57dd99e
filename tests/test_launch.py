"""companion.launch: a run's children are stopped with it, also when the run is ended by SIGTERM."""

import os
import signal
import subprocess
import sys
import textwrap

import pytest
from procs import ROOT

RUN = textwrap.dedent("""
    import sys, time
    from companion.launch import Launch
    with Launch() as run:
        child = run.start("sleeper", [sys.executable, "-c", "import time; print('up', flush=True); time.sleep(60)"],
                          ready="up")
        print(child.popen.pid, flush=True)
        time.sleep(60)
""")


def test_a_run_ended_by_sigterm_stops_its_children_first():
    run = subprocess.Popen([sys.executable, "-c", RUN], cwd=ROOT, stdout=subprocess.PIPE, text=True)
    try:
        child = int(run.stdout.readline())
        run.send_signal(signal.SIGTERM)
        assert run.wait(timeout=30) == 128 + signal.SIGTERM
        with pytest.raises(ProcessLookupError):  # stopped and reaped before the run exited
            os.kill(child, 0)
    finally:
        run.kill()
        run.wait()
