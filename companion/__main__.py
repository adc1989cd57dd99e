"""`python -m companion` is `shoal companion`."""

import sys

from companion.daemon import main

if __name__ == "__main__":
    sys.exit(main())
