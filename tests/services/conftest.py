import os
from pathlib import Path
import sys

sys.path.insert(0, str(Path(__file__).parent))
# Tests must not pick up a developer's token for the replay/parameter services.
os.environ.pop("DECADQN_TOKEN", None)
os.environ.pop("RAY_ADDRESS", None)
# Ray's token authentication and the session's compile cache are set up in tests/conftest.py,
# before any test module imports Ray or JAX.
