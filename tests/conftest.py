import sys
from pathlib import Path

# the tests' helper modules (procs.py, e2e.py) sit next to them
sys.path.insert(0, str(Path(__file__).parent))
