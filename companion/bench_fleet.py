"""``python -m companion.bench_fleet``: the fleet benchmark under the name it had before ``shoal bench fleet``.

Scripts that run it this way keep working; the benchmark is `companion.bench.fleet`.
"""

import sys

from companion.bench.fleet import main

if __name__ == "__main__":
    sys.exit(main())
