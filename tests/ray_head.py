"""A real single-node Ray cluster for the tests (`ray start --head` on loopback), and the
session's shared one.

Starting a Ray cluster costs 10-30 s of a 2-core machine and a few hundred MiB, so the tests
that only need *a* cluster share one per session: the fault and role-restart tests join it
with ray.init from their own process, the sweep tests submit jobs to it, the SIGTERM test's
cluster-mode run places its roles on it. Their files run on one xdist worker, one after
another (the scheduler in tests/conftest.py groups SHARED_HEAD_FILES), so one head serves
them all and no test's kills meet another test's run. Tests that prove something about
starting a cluster (a local run's own Ray, the netns hosts) start their own."""
from __future__ import annotations

import os
from pathlib import Path
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request

ROOT = Path(__file__).resolve().parents[1]

# The files whose tests use the `shared_ray_head` fixture, relative to the repository root
# as xdist names them; a test elsewhere that asks for it fails (conftest.py), since its file
# would run on the other worker and start a second head.
SHARED_HEAD_FILES = frozenset({
    "tests/services/test_faults.py",
    "tests/services/test_role_restarts.py",
    "tests/services/test_sigterm.py",
    "tests/services/test_unpolled_acks.py",
    "tests/observability/test_sweep_ray.py",
})
SHARED_HEAD_SCOPE = "shared-ray-head"


def _unassigned_ports() -> range:
    """Ports the kernel never hands out on its own: below its ephemeral range (the ports an
    outgoing connection or a bind to port 0 gets) and above Ray's worker ports (10002-19999
    by default). A port from port 0 goes back to that pool when its server is killed, and
    any connection on the machine can take it before a test restarts the server there (a
    CI run lost a replay restart to EADDRINUSE so); one from here stays free."""
    try:
        low = int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        low = 32768
    return range(20000, low) if low - 20000 >= 1000 else range(0)


_handed_out: set[int] = set()


def free_port() -> int:
    """A port free now on 127.0.0.1 that no earlier call in this process gave; from
    _unassigned_ports when the machine has such a range, else the kernel's. Each xdist worker
    draws from its own share of the range (every n-th port), so two workers never hand out
    the same one; at random within it (not the `random` that tests seed)."""
    import random

    ports = _unassigned_ports()
    worker, workers = os.environ.get("PYTEST_XDIST_WORKER", "gw0"), os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1")
    if ports and worker.startswith("gw") and worker[2:].isdigit() and workers.isdigit() and int(workers) > 1:
        ports = ports[int(worker[2:]) % int(workers)::int(workers)]
    draw = random.SystemRandom()
    for _ in range(200 if ports else 0):
        port = draw.choice(ports)
        if port in _handed_out:
            continue
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
        _handed_out.add(port)
        return port
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# The interpreter running the tests is the project's venv; its `ray` and `python` run the cluster.
VENV_BIN = Path(sys.executable).parent


class RayHead:
    """A real single-node Ray cluster from `ray start --head --block`, on loopback, with its
    own temp dir, ports and auth token, so it never touches another Ray on this machine;
    stopped by signalling its own `ray start` process (never `ray stop`, which stops every
    Ray here)."""

    def __init__(self, num_cpus: int = 2, token: Path | None = None, env: dict | None = None):
        """token: the file of the cluster's auth token; by default one of its own. The
        session's shared head takes the session's (tests/conftest.py), so that a test's own
        process can join it with ray.init. env: more variables for the head and its workers."""
        import secrets
        import tempfile

        # Short: Ray's Unix socket paths live under the temp dir and must fit 107 bytes.
        self.temp = Path(tempfile.mkdtemp(prefix="rt", dir="/tmp"))
        if token is None:
            token = self.temp / "token"
            token.write_text(secrets.token_hex(32))
        self.env = {**os.environ, "RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN_PATH": str(token),
                    "PATH": f"{VENV_BIN}{os.pathsep}{os.environ.get('PATH', '')}"}
        self.env.pop("RAY_ADDRESS", None)
        # The dashboard's forkserver leaves a pymp-* folder in TMPDIR when the head is stopped:
        # in the head's own temp dir, which stop() removes.
        (self.temp / "tmp").mkdir()
        self.env["TMPDIR"] = str(self.temp / "tmp")
        self.env.update(env or {})
        # Ray's workers inherit the raylet's environment: the runs announce themselves here.
        self.sd_dir = self.temp / "prometheus_sd"
        self.sd_dir.mkdir()
        self.env["DECADQN_PROM_SD_DIR"] = str(self.sd_dir)
        ports: list[int] = []  # distinct (free_port's own promise; kept for the kernel's fallback)
        while len(ports) < 7:
            port = free_port()
            if port not in ports:
                ports.append(port)
        self.dashboard_port, self.metrics_port = ports[1], ports[6]
        self.gcs_address = f"127.0.0.1:{ports[0]}"
        self.dashboard = f"http://127.0.0.1:{self.dashboard_port}"
        self.log = self.temp / "ray_start.log"
        self.proc = subprocess.Popen(
            [str(VENV_BIN / "ray"), "start", "--head", "--block", "--node-ip-address=127.0.0.1",
             f"--port={ports[0]}", f"--num-cpus={num_cpus}", "--include-dashboard=true",
             "--dashboard-host=127.0.0.1", f"--dashboard-port={ports[1]}",
             f"--dashboard-agent-listen-port={ports[2]}", f"--dashboard-agent-grpc-port={ports[3]}",
             f"--ray-client-server-port={ports[4]}", f"--runtime-env-agent-port={ports[5]}",
             f"--metrics-export-port={ports[6]}", f"--temp-dir={self.temp / 'ray'}", "--disable-usage-stats"],
            stdout=self.log.open("w"), stderr=subprocess.STDOUT, env=self.env, start_new_session=True)
        up_s = 300  # generous: the loop ends as soon as the dashboard answers; a loaded machine is slow
        deadline = time.monotonic() + up_s
        while True:
            if self.proc.poll() is not None:
                raise RuntimeError("ray start failed:\n" + self.log.read_text())
            try:
                urllib.request.urlopen(self.dashboard + "/api/version", timeout=2)
                break
            except urllib.error.HTTPError:
                break  # it answers (401 without the token): it is up
            except OSError as err:
                if time.monotonic() > deadline:
                    self.stop()
                    raise RuntimeError(f"the Ray dashboard did not come up within {up_s} s:\n"
                                       + self.log.read_text()) from err
                time.sleep(0.5)

    @property
    def sd_file(self) -> Path:
        return self.temp / "ray" / "prom_metrics_service_discovery.json"

    def submit(self, *entrypoint: str, timeout: float = 300, cwd: Path = ROOT,
               options: tuple[str, ...] = ()) -> subprocess.CompletedProcess:
        """`ray job submit` as the docs tell it (deploy/ray/runtime_env.yaml, the repository
        as working dir); options go before the entrypoint (e.g. --no-wait)."""
        return self.job("submit", "--runtime-env", str(ROOT / "deploy" / "ray" / "runtime_env.yaml"),
                        "--working-dir", ".", *options, "--", *entrypoint, timeout=timeout, cwd=cwd)

    def job(self, command: str, *args: str, timeout: float = 300, cwd: Path = ROOT) -> subprocess.CompletedProcess:
        """`ray job COMMAND --address <this head's dashboard> ARGS`."""
        return subprocess.run([str(VENV_BIN / "ray"), "job", command, "--address", self.dashboard, *args],
                              cwd=cwd, env=self.env, capture_output=True, text=True, timeout=timeout)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)  # `ray start --block` stops what it started
            try:
                self.proc.wait(60)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(10)
        shutil.rmtree(self.temp, ignore_errors=True)
