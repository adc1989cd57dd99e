"""The benchmarks of ``shoal bench``: one module each, their shared parts in `companion.bench.core`.

`companion.bench.suite` lists them and is the command (``python -m companion.bench``
is ``shoal bench``); ``planner``, ``replan``, ``upload``, ``fleet`` and ``moving``
are the benchmarks, `companion.bench.report` writes the page.
"""
