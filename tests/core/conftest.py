from pathlib import Path
import sys

# The core tests share small helpers (tests/core/helpers.py).
sys.path.insert(0, str(Path(__file__).parent))
