import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
# Tests must not pick up a developer's token for the replay/parameter services.
os.environ.pop("DECADQN_TOKEN", None)
