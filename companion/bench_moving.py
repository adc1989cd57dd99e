"""``python -m companion.bench_moving``: the moving-obstacle benchmark under the name it had before ``shoal bench moving``.

Scripts that run it this way keep working; the benchmark is `companion.bench.moving`.
"""

import sys

from companion.bench.moving import main

if __name__ == "__main__":
    sys.exit(main())
