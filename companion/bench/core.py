"""What every benchmark of ``shoal bench`` shares: its description, its results, the targets, the progress bar.

A benchmark is a `Benchmark`: ``work(opts)`` says how many progress units it
will report and ``run(opts, progress)`` measures and returns a `BenchOutput`,
its tables (written to the Markdown page and one CSV each) and its `Target`
results (they fill the row of `TARGETS` with the same ``what``). A benchmark
that can also run on its own, with options of its own, gives its ``main(argv)``
(``shoal bench NAME ...``). The list of benchmarks is in `companion.bench.suite`.
"""

from __future__ import annotations

import csv
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]  # the repository: its config/ and tests/data/

# The targets the project holds itself to, in the order of the report; a benchmark's
# Target with the same ``what`` fills the row.
TARGETS = [
    ("paper setting 30 x 30 20 %: median planning time (warm)", "<= 15 ms"),
    ("paper setting: mean grid length / optimal", "<= 1.005"),
    ("paper setting: success", "100 %"),
    ("100 x 100 25 %: median planning time (warm)", "<= 150 ms"),
    ("100 x 100 25 %: success", ">= 99 %"),
    ("100 x 100 25 %: mean grid length / optimal", "<= 1.02"),
    ("adaptive vs basic: mean length", "adaptive <= basic"),
    ("obstacle report -> new mission accepted", "p95 <= 250 ms on loopback"),
    ("20-item mission upload", "<= 100 ms on loopback; completes under 30 % loss"),
    ("fleet: 16 fish on 64 x 64", "zero collisions, all arrive"),
]


@dataclass
class Table:
    """One result table: written as a Markdown section and as ``<name>.csv``."""

    name: str
    title: str
    columns: list[str]
    rows: list[list] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    def markdown(self) -> str:
        """The table as GitHub Markdown.

        >>> print(Table("t", "T", ["a", "b"], [[1, "x"]]).markdown())
        ### T
        <BLANKLINE>
        | a | b |
        | --- | --- |
        | 1 | x |
        """
        lines = [f"### {self.title}", "", "| " + " | ".join(self.columns) + " |",
                 "| " + " | ".join("---" for _ in self.columns) + " |"]
        lines += ["| " + " | ".join(str(v) for v in row) + " |" for row in self.rows]
        if self.notes:
            lines += [""] + [f"- {n}" for n in self.notes]
        return "\n".join(lines)

    def write_csv(self, directory: Path) -> Path:
        path = directory / f"{self.name}.csv"
        with path.open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow(self.columns)
            w.writerows(self.rows)
        return path


@dataclass(frozen=True)
class Target:
    """One row of the targets table: what, the target, the measured figure and whether it was met."""

    what: str
    target: str
    measured: str
    passed: bool | None  # None: not measured


@dataclass
class BenchOutput:
    tables: list[Table] = field(default_factory=list)
    targets: list[Target] = field(default_factory=list)


@dataclass(frozen=True)
class BenchOptions:
    quick: bool = False
    trials: int = 100
    seed: int = 0
    out: Path | None = None  # the report's directory: a benchmark keeps the files of a failed run there


@dataclass(frozen=True)
class Benchmark:
    """One benchmark of ``shoal bench``; ``main`` is its own command line, if it has one."""

    name: str
    describe: str
    work: Callable[[BenchOptions], int]
    run: Callable[[BenchOptions, Progress], BenchOutput]
    main: Callable[[list[str] | None], int] | None = None


class Progress:
    """A text progress bar on stderr, redrawn in place with ``\\r``."""

    WIDTH = 30

    def __init__(self, total: int, stream=None):
        self.total = max(total, 1)
        self.done = 0
        self.stream = stream if stream is not None else sys.stderr
        self.label = ""
        self.t0 = time.monotonic()

    def step(self, label: str | None = None, n: int = 1) -> None:
        self.done = min(self.done + n, self.total)
        if label is not None:
            self.label = label
        self.draw()

    def draw(self) -> None:
        filled = round(self.WIDTH * self.done / self.total)
        bar = "#" * filled + "-" * (self.WIDTH - filled)
        elapsed = time.monotonic() - self.t0
        self.stream.write(f"\r[{bar}] {self.done}/{self.total} {elapsed:5.0f} s  {self.label:<40.40}")
        self.stream.flush()

    def close(self) -> None:
        self.stream.write("\n")
        self.stream.flush()


def nearest_rank(values: list[float], q: float) -> float:
    """The q-th percentile by nearest rank (q in 0..100); nan for no values.

    >>> nearest_rank(list(range(1, 101)), 95), nearest_rank([3.0, 1.0, 2.0], 50)
    (95, 2.0)
    """
    ordered = sorted(values)
    return ordered[max(0, math.ceil(q * len(ordered) / 100) - 1)] if ordered else float("nan")
