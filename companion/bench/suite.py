"""``shoal bench``: the planner against the exact optimum and the paper, the companion and the fleet against the targets.

``shoal bench [--quick] [--out DIR] [--trials N] [--seed S] [--only NAME ...]``
runs the benchmarks of `BENCHMARKS` (all, or those named), shows a progress
bar, and writes ``bench.md`` (the targets table first, then each benchmark's
tables) and one CSV per table under ``--out``. ``shoal bench NAME [options]``
runs one benchmark: on its own command line if it has one (``fleet``,
``moving``, ``upload``), else as ``--only NAME`` with the options above.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from companion.bench import crowd, fleet, moving, planner, replan, scale, upload
from companion.bench.core import BenchOptions, Progress
from companion.bench.report import load_average, machine_info, render_markdown, targets_table, write_report

# In the order they run and report.
BENCHMARKS = (planner.BENCHMARK, crowd.BENCHMARK, replan.BENCHMARK, upload.BENCHMARK, fleet.BENCHMARK,
              moving.BENCHMARK, scale.BENCHMARK)
BY_NAME = {b.name: b for b in BENCHMARKS}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="shoal bench", description=__doc__.splitlines()[0],
                                epilog="shoal bench NAME --help: the options of one benchmark "
                                       f"({', '.join(b.name for b in BENCHMARKS if b.main)})")
    p.add_argument("--quick", action="store_true", help="fewer trials, no 200 x 200, one scale run of each ring")
    p.add_argument("--out", default="bench-out", help="directory for bench.md, the CSV files and the files of "
                                                    "a scale run that missed its target (default %(default)s)")
    p.add_argument("--trials", type=int, default=None, help="maps per setting (default 100, quick 10)")
    p.add_argument("--seed", type=int, default=0, help="seed of the maps and the colonies (default 0)")
    p.add_argument("--only", nargs="*", metavar="NAME",
                   help=f"run only these benchmarks ({', '.join(BY_NAME)})")
    return p


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    only = None
    if argv and argv[0] in BY_NAME:
        chosen = BY_NAME[argv[0]]
        if chosen.main is not None:
            return chosen.main(argv[1:])
        only = [chosen.name]
    args = build_parser().parse_args(argv[1:] if only else argv)
    if only:
        args.only = only
    trials = args.trials if args.trials is not None else (10 if args.quick else 100)
    if trials < 1:
        print(f"shoal bench: --trials must be >= 1, not {trials}", file=sys.stderr)
        return 2
    unknown = [n for n in args.only or [] if n not in BY_NAME]
    if unknown:
        print(f"shoal bench: --only {unknown[0]!r}: no such benchmark (have {', '.join(BY_NAME)})",
              file=sys.stderr)
        return 2
    opts = BenchOptions(quick=args.quick, trials=trials, seed=args.seed, out=Path(args.out))
    chosen = [BY_NAME[n] for n in (args.only or BY_NAME)]
    info = machine_info()
    t0 = time.monotonic()
    progress = Progress(sum(b.work(opts) for b in chosen))
    outputs = [b.run(opts, progress) for b in chosen]
    progress.close()
    tables = [targets_table([t for o in outputs for t in o.targets])] + [t for o in outputs for t in o.tables]
    command = "shoal bench " + " ".join(argv) if argv else "shoal bench"
    info["load average at end"] = load_average()
    text = render_markdown(command.strip(), info, opts, tables, time.monotonic() - t0)
    out = Path(args.out)
    try:
        write_report(out, text, tables)
    except OSError as exc:
        print(f"shoal bench: --out {out}: cannot write ({exc.strerror or exc})", file=sys.stderr)
        return 2
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
