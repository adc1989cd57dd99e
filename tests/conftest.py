import sys
from pathlib import Path

# tests/procs.py is a helper module next to the tests
sys.path.insert(0, str(Path(__file__).parent))
