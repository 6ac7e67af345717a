"""Session-wide settings that must exist before any test module is imported."""
import os
import tempfile
from pathlib import Path

# Ray's token authentication (on by default in 2.60) with a token of this test session, set
# before Ray is imported anywhere: Ray reads the mode once, and a cluster started by
# ray.init would otherwise write ~/.ray/auth_token.
_ray_token = Path(tempfile.mkdtemp(prefix="decadqn-ray-token-")) / "auth_token"
_ray_token.write_text("decadqn-tests-" + os.urandom(16).hex())
os.environ["RAY_AUTH_MODE"] = "token"
os.environ["RAY_AUTH_TOKEN_PATH"] = str(_ray_token)


# The runs of the tests announce their exporters in a directory of this session, not in the
# machine's /tmp/decadqn/prometheus_sd that a developer's own Prometheus may watch.
os.environ["DECADQN_PROM_SD_DIR"] = tempfile.mkdtemp(prefix="decadqn-prom-sd-")
