"""The report of a ``shoal bench`` run: the targets table, the Markdown page and its CSV files."""

from __future__ import annotations

import datetime as _dt
import math
import os
import platform
from pathlib import Path

import numpy as np

from companion.bench.core import TARGETS, BenchOptions, Table, Target
from companion.config import PlannerConfig


def machine_info() -> dict[str, str]:
    import numba

    return {
        "date": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "cpu count": str(os.cpu_count()),
        "cpu": platform.processor() or platform.machine(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "numba": numba.__version__,
        "load average at start (1/5/15 min)": load_average(),
    }


def load_average() -> str:
    """The 1/5/15-minute load average (other work on a shared machine skews the times)."""
    values = os.getloadavg() if hasattr(os, "getloadavg") else (math.nan,) * 3
    return " / ".join(f"{v:.2f}" for v in values)


def targets_table(measured: list[Target]) -> Table:
    """Every row of `TARGETS`, filled by the measured `Target` of the same ``what``, then any others."""
    by_what = {t.what: t for t in measured}
    t = Table("targets", "Targets", ["what", "target", "measured", "result"])
    rows = [by_what.get(w, Target(w, target, "not measured (no benchmark in this run measures it)", None))
            for w, target in TARGETS]
    rows += [m for m in measured if m.what not in {w for w, _ in TARGETS}]
    for r in rows:
        t.rows.append([r.what, r.target, r.measured, {True: "PASS", False: "MISS", None: "—"}[r.passed]])
    return t


def render_markdown(command: str, info: dict[str, str], opts: BenchOptions, tables: list[Table],
                    seconds: float) -> str:
    cfg = PlannerConfig()
    lines = ["## Benchmark", "", f"Command: `{command}` ({seconds:.0f} s)", "",
             "Machine: " + "; ".join(f"{k} {v}" for k, v in info.items()) + ".", "",
             f"Planner parameters: ants {cfg.ants}, cycles {cfg.iterations}, alpha {cfg.alpha}, beta {cfg.beta}, "
             f"rho_0 {cfg.rho}, rho_min {cfg.rho_min}, stall {cfg.stall}, heuristic {cfg.heuristic}, "
             f"{cfg.connectivity}-connected; trials {opts.trials}{' (quick)' if opts.quick else ''}, "
             f"seed {opts.seed}. Times are medians unless marked p95.", ""]
    for t in tables:
        lines += [t.markdown(), ""]
    return "\n".join(lines)


def write_report(out: Path, text: str, tables: list[Table]) -> None:
    """``bench.md`` and one CSV per table under ``out`` (created if missing); OSError if it cannot."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench.md").write_text(text + "\n")
    for t in tables:
        t.write_csv(out)
