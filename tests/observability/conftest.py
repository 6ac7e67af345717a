import os
from pathlib import Path
import sys

sys.path.insert(0, str(Path(__file__).parent))
# Keep a developer's metrics settings out of the tests; each test sets what it needs (the
# discovery directory is the session's own, from tests/conftest.py).
for _var in ("DECADQN_METRICS", "DECADQN_METRICS_PORT", "DECADQN_METRICS_HOST",
             "DECADQN_METRICS_ADVERTISE_HOST", "DECADQN_TOKEN"):
    os.environ.pop(_var, None)
