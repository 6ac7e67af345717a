import os
from pathlib import Path
import sys

sys.path.insert(0, str(Path(__file__).parent))
# Tests must not pick up a developer's token for the replay/parameter services.
os.environ.pop("DECADQN_TOKEN", None)
os.environ.pop("RAY_ADDRESS", None)

# Ray's token authentication for the session is set up in tests/conftest.py, before any
# test module imports Ray.
import jax  # noqa: E402

from decadqn_files.private import USER_CACHE, resolve_compile_cache  # noqa: E402

# Tests build the same programs again and again (each learner, trainer and role process):
# a persistent cache lets them compile once per machine. The roles use the same directory
# (services.compile_cache).
jax.config.update("jax_compilation_cache_dir", resolve_compile_cache(USER_CACHE))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
