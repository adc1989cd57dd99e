"""``python -m companion.mavlink.bench_upload``: the mission-upload benchmark under the name it had before ``shoal bench upload``.

Scripts that run it this way keep working; the benchmark is `companion.bench.upload`.
"""

import sys

from companion.bench.upload import main

if __name__ == "__main__":
    sys.exit(main())
