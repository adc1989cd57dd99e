"""What ``shoal bench`` keeps of a scale run that missed its target (file handling only; the runs themselves
are the benchmark's, minutes each)."""

from __future__ import annotations

import subprocess

from companion.bench.scale import _keep


def test_a_missed_run_keeps_its_files_and_output(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / "companion.log").write_text("fish 7: stopped\n")
    (run / "sitl-summary.json").write_text('{"collisions": 2}')
    proc = subprocess.CompletedProcess(["bench"], 1, stdout="64 fish, 2 collisions\n", stderr="timeout\n")
    keep = tmp_path / "out" / "scale-ring64-run1"
    said = _keep(run, proc, keep)
    assert said == f"its files (companion and emulator logs, summary, plans) are kept in {keep}"
    assert sorted(p.name for p in keep.iterdir()) == ["companion.log", "output.txt", "sitl-summary.json"]
    assert (keep / "companion.log").read_text() == "fish 7: stopped\n"
    assert (keep / "output.txt").read_text() == "64 fish, 2 collisions\ntimeout\n"


def test_a_run_kept_again_replaces_the_old_files(tmp_path):
    keep = tmp_path / "scale-ring48-run2"
    keep.mkdir()
    (keep / "old.log").write_text("an earlier report's run\n")
    run = tmp_path / "run"
    run.mkdir()
    (run / "companion.log").write_text("new\n")
    _keep(run, subprocess.CompletedProcess([], 0, stdout="", stderr=""), keep)
    assert sorted(p.name for p in keep.iterdir()) == ["companion.log", "output.txt"]


def test_files_that_cannot_be_kept_are_said_so_and_the_benchmark_goes_on(tmp_path):
    (tmp_path / "out").write_text("a file where the report's directory should be")
    run = tmp_path / "run"
    run.mkdir()
    keep = tmp_path / "out" / "scale-ring64-run3"
    said = _keep(run, subprocess.CompletedProcess([], 0, stdout="", stderr=""), keep)
    assert said.startswith(f"its files could not be kept in {keep} (")
