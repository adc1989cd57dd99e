"""``shoal plan`` as a user runs it: a subprocess, its JSON, its one-line errors and exit codes 0/1/2."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from companion import plan_cmd
from companion.grid import step_allowed

ROOT = Path(__file__).resolve().parent.parent
MAPS = ROOT / "config" / "maps"
JSON_FIELDS = ("cells", "length", "waypoints", "smoothed_length", "best_iteration", "history",
               "elapsed_s", "status", "ants", "iterations", "alpha", "beta", "rho_min", "seed")


def shoal_plan(*args: str, timeout_s: float = 120.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "companion.cli", "plan", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout_s)


@pytest.fixture
def wall_map(tmp_path) -> Path:
    """5 x 5 with a wall at column 2, rows 1-3: from (2, 0) to (2, 4) the optimum is 4 + 2 sqrt 2."""
    path = tmp_path / "wall.map"
    path.write_text("type octile\nheight 5\nwidth 5\nmap\n.....\n..@..\n..@..\n..@..\n.....\n")
    return path


def test_json_output_and_exit_0(wall_map):
    p = shoal_plan("--map", str(wall_map), "--start", "2,0", "--goal", "2,4", "--ants", "10",
                   "--iterations", "20", "--seed", "1", "--json")
    assert p.returncode == 0, p.stderr
    d = json.loads(p.stdout)
    for key in JSON_FIELDS:
        assert key in d, key
    assert d["status"] == "ok" and d["cells"][0] == [2, 0] and d["cells"][-1] == [2, 4]
    assert d["length"] == pytest.approx(4 + 2 * math.sqrt(2))
    assert d["waypoints"][0] == [2, 0] and d["waypoints"][-1] == [2, 4]
    assert d["smoothed_length"] <= d["length"]
    assert d["ants"] == 10 and d["iterations"] == 20 and d["seed"] == 1 and len(d["history"]) == 20
    grid = np.zeros((5, 5), bool)
    grid[1:4, 2] = True
    assert all(step_allowed(grid, tuple(a), tuple(b)) for a, b in zip(d["cells"], d["cells"][1:]))


def test_no_path_exit_1_still_prints_json():
    p = shoal_plan("--map", str(MAPS / "enclosed10.map"), "--start", "0,0", "--goal", "7,7",
                   "--iterations", "3", "--json")
    assert p.returncode == 1, p.stderr
    d = json.loads(p.stdout)
    assert d["status"] == "no_path" and d["cells"] == [] and d["length"] is None


@pytest.mark.parametrize(
    "args, words",
    [
        (["--start", "1,2"], ["--start 1,2", "blocked", "wall.map"]),
        (["--goal", "9,0"], ["--goal 9,0", "off the 5 x 5 grid", "wall.map"]),
        (["--start", "1;2"], ["--start '1;2'", "expected R,C"]),
        (["--map", "MISSING.map"], ["MISSING.map", "no such map file"]),
        (["--map", "BAD"], ["bad.map:5", "unknown terrain 'X'"]),
        (["--ants", "0"], ["ants=0"]),
    ],
)
def test_bad_input_exit_2_one_line(wall_map, tmp_path, args, words):
    bad = tmp_path / "bad.map"
    bad.write_text("type octile\nheight 2\nwidth 2\nmap\n.X\n..\n")
    options = {"--map": str(wall_map), "--start": "0,0", "--goal": "4,4"}
    substitutes = {"BAD": str(bad), "MISSING.map": str(tmp_path / "MISSING.map")}
    options.update({o: substitutes.get(v, v) for o, v in zip(args[::2], args[1::2])})
    argv = [word for pair in options.items() for word in pair]
    p = shoal_plan(*argv)
    assert p.returncode == 2
    assert p.stdout == ""
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in p.stderr, p.stderr
    assert lines[0].startswith("shoal plan: ")
    for w in words:
        assert w in lines[0]


def test_argparse_error_is_exit_2():
    p = shoal_plan("--start", "0,0", "--goal", "1,1")  # no --map
    assert p.returncode == 2 and "--map" in p.stderr


# --------------------------------------------------------------------------
# In-process (same main(argv)): summary, --compare, --plot, A*
# --------------------------------------------------------------------------


def test_summary_compare_and_plot(wall_map, tmp_path, capsys):
    out = tmp_path / "plan.png"
    code = plan_cmd.main(["--map", str(wall_map), "--start", "2,0", "--goal", "2,4", "--ants", "8",
                          "--iterations", "10", "--seed", "4", "--compare", "--plot", str(out)])
    text = capsys.readouterr().out
    assert code == 0
    assert "5 x 5, start (2, 0) -> goal (2, 4)" in text
    assert "adaptive ACO: length 6.828" in text and "basic ACO: length" in text and "seed 4" in text
    assert "waypoints: 2,0 " in text
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_compare_json_runs_both_variants_on_one_seed(wall_map, capsys):
    code = plan_cmd.main(["--map", str(wall_map), "--start", "2,0", "--goal", "2,4", "--ants", "5",
                          "--iterations", "5", "--seed", "9", "--compare", "--basic", "--json"])
    d = json.loads(capsys.readouterr().out)
    assert code == 0
    assert d["adaptive"] is False and d["compare"]["adaptive"] is True
    assert d["seed"] == d["compare"]["seed"] == 9


def test_astar_four_connected(wall_map, capsys):
    code = plan_cmd.main(["--map", str(wall_map), "--start", "2,0", "--goal", "2,4", "--algorithm", "astar",
                          "--connectivity", "4", "--json"])
    d = json.loads(capsys.readouterr().out)
    assert code == 0 and d["algorithm"] == "astar" and d["length"] == 8.0
    assert all(abs(a[0] - b[0]) + abs(a[1] - b[1]) == 1 for a, b in zip(d["cells"], d["cells"][1:]))


def test_npy_map(tmp_path, capsys):
    grid = np.zeros((4, 6), bool)
    grid[:3, 3] = True
    np.save(tmp_path / "g.npy", grid)
    code = plan_cmd.main(["--map", str(tmp_path / "g.npy"), "--start", "0,0", "--goal", "0,5",
                          "--algorithm", "astar", "--json"])
    d = json.loads(capsys.readouterr().out)
    assert code == 0 and d["cells"][0] == [0, 0] and d["cells"][-1] == [0, 5]
    assert [3, 3] in d["cells"]  # the only gap in the wall


def test_unwritable_plot_is_exit_2(wall_map, tmp_path, capsys):
    code = plan_cmd.main(["--map", str(wall_map), "--start", "2,0", "--goal", "2,4", "--algorithm", "astar",
                          "--plot", str(tmp_path / "no" / "such" / "dir.png")])
    err = capsys.readouterr().err
    assert code == 2 and "--plot" in err and "cannot write" in err


# --------------------------------------------------------------------------
# shoal bench: the pieces of its report (the full run is measured, not tested)
# --------------------------------------------------------------------------


def test_bench_stats_of_hand_runs():
    from companion.bench.planner import Run, Stats

    runs = [Run(True, 10.0, 1.0, 2.0, 1), Run(True, 12.0, 1.2, 4.0, 3), Run(False, math.inf, math.inf, 6.0, 0)]
    s = Stats.of(runs)
    assert s.maps == 3 and s.success == pytest.approx(2 / 3)
    assert s.mean_ratio == pytest.approx(1.1) and s.mean_length == pytest.approx(11.0)
    assert s.median_ms == 4.0 and s.p95_ms == pytest.approx(5.8) and s.median_cycles == 2.0


def test_bench_targets_table_marks_unmeasured_rows():
    from companion.bench.core import TARGETS, Target
    from companion.bench.report import targets_table

    what, target = TARGETS[0]
    t = targets_table([Target(what, target, "19.0 ms", False)])
    assert len(t.rows) == len(TARGETS)
    assert t.rows[0] == [what, target, "19.0 ms", "MISS"]
    assert t.rows[-1][2].startswith("not measured") and t.rows[-1][3] == "—"


def test_bench_cases_are_seeded_and_solvable():
    from companion.bench.planner import Setting, solvable_cases

    a, drawn = solvable_cases(Setting(12, 0.3), trials=4, seed=1)
    b, _ = solvable_cases(Setting(12, 0.3), trials=4, seed=1)
    assert len(a) == 4 and drawn >= 4
    for x, y in zip(a, b):
        assert np.array_equal(x.grid, y.grid) and x.optimal == y.optimal
        assert x.start == (0, 0) and x.goal == (11, 11) and math.isfinite(x.optimal)


def test_bench_progress_bar_redraws_in_place():
    import io

    from companion.bench.core import Progress

    stream = io.StringIO()
    p = Progress(4, stream)
    p.step("a")
    p.step("b", 3)
    p.close()
    text = stream.getvalue()
    assert text.count("\r") == 2 and "1/4" in text and "[" + "#" * 30 + "] 4/4" in text and text.endswith("\n")
