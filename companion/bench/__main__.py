"""``python -m companion.bench`` is ``shoal bench``."""

import sys

from companion.bench.suite import main

sys.exit(main())
