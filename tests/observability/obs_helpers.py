"""Helpers for the observability tests: a real Prometheus server, dashboard queries."""
from __future__ import annotations

import json
import os
from pathlib import Path
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.parse
import urllib.request

import yaml

ROOT = Path(__file__).resolve().parents[2]
SHIPPED_CONFIG = ROOT / "deploy" / "prometheus" / "prometheus.yml"
DASHBOARD_DIR = ROOT / "deploy" / "grafana" / "dashboards"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def scrape_config_for_test(sd_dir: Path, port: int, ray_sd_file: Path) -> dict:
    """The shipped scrape config with the discovery paths pointed at a test's directories
    and a 1 s scrape interval; everything else as shipped."""
    cfg = yaml.safe_load(SHIPPED_CONFIG.read_text())
    cfg["global"].update(scrape_interval="1s", scrape_timeout="1s")
    jobs = {j["job_name"]: j for j in cfg["scrape_configs"]}
    jobs["decadqn"]["file_sd_configs"] = [{"files": [str(sd_dir / "*.json")], "refresh_interval": "1s"}]
    jobs["ray"]["file_sd_configs"] = [{"files": [str(ray_sd_file)], "refresh_interval": "1s"}]
    jobs["prometheus"]["static_configs"] = [{"targets": [f"127.0.0.1:{port}"]}]
    return cfg


class Prometheus:
    def __init__(self, binary: str, config: dict, workdir: Path, port: int):
        self.port = port
        workdir.mkdir(parents=True, exist_ok=True)
        cfg_path = workdir / "prometheus.yml"
        cfg_path.write_text(yaml.safe_dump(config))
        self.log = workdir / "prometheus.log"
        self.proc = subprocess.Popen(
            [binary, f"--config.file={cfg_path}", f"--storage.tsdb.path={workdir / 'data'}",
             f"--web.listen-address=127.0.0.1:{port}", "--log.level=warn"],
            stdout=self.log.open("w"), stderr=subprocess.STDOUT)
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"prometheus exited with {self.proc.returncode}:\n{self.log.read_text()}")
            try:
                if urllib.request.urlopen(f"http://127.0.0.1:{port}/-/ready", timeout=2).status == 200:
                    return
            except OSError:
                time.sleep(0.2)
        self.stop()
        raise RuntimeError("prometheus did not become ready in 60 s")

    def api(self, path: str, **params) -> dict:
        url = f"http://127.0.0.1:{self.port}/api/v1/{path}"
        if params:
            url += "?" + urllib.parse.urlencode(params, doseq=True)
        with urllib.request.urlopen(url, timeout=10) as r:
            body = json.loads(r.read())
        assert body["status"] == "success", body
        return body["data"]

    def query(self, expr: str) -> list[dict]:
        return self.api("query", query=expr)["result"]

    def targets(self) -> list[dict]:
        return self.api("targets")["activeTargets"]

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)


def dashboards() -> dict[str, dict]:
    return {p.name: json.loads(p.read_text()) for p in sorted(DASHBOARD_DIR.glob("*.json"))}


def panels(dashboard: dict):
    for p in dashboard["panels"]:
        yield p
        yield from p.get("panels", [])  # panels inside a collapsed row


def panel_queries(dashboard: dict) -> list[tuple[str, str]]:
    """(panel title, PromQL) for every target of every panel."""
    return [(p["title"], t["expr"]) for p in panels(dashboard) for t in p.get("targets", [])]


def variable_queries(dashboard: dict) -> list[tuple[str, str]]:
    return [(v["name"], v["definition"]) for v in dashboard["templating"]["list"] if v["type"] == "query"]


def substitute(expr: str, rate_interval: str = "10s") -> str:
    """What Grafana sends for 'All' of every variable."""
    expr = expr.replace("$__rate_interval", rate_interval).replace("$__interval", rate_interval)
    return re.sub(r"\$(run|algorithm|environment)\b", ".*", expr)


METRIC_NAME = re.compile(r"\b(decadqn_[a-z0-9_]+)\b")


def metric_names_in(expr: str) -> set[str]:
    return set(METRIC_NAME.findall(expr))


# The interpreter running the tests is the project's venv; its `ray` and `python` run the cluster.
VENV_BIN = Path(sys.executable).parent


class RayHead:
    """A real single-node Ray cluster from `ray start --head --block`, on loopback, with its
    own temp dir, ports and auth token, so it never touches another Ray on this machine;
    stopped by signalling its own `ray start` process (never `ray stop`, which stops every
    Ray here)."""

    def __init__(self, num_cpus: int = 2):
        import secrets
        import tempfile

        # Short: Ray's Unix socket paths live under the temp dir and must fit 107 bytes.
        self.temp = Path(tempfile.mkdtemp(prefix="rt", dir="/tmp"))
        token = self.temp / "token"
        token.write_text(secrets.token_hex(32))
        self.env = {**os.environ, "RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN_PATH": str(token),
                    "PATH": f"{VENV_BIN}{os.pathsep}{os.environ.get('PATH', '')}"}
        self.env.pop("RAY_ADDRESS", None)
        # Ray's workers inherit the raylet's environment: the runs announce themselves here.
        self.sd_dir = self.temp / "prometheus_sd"
        self.sd_dir.mkdir()
        self.env["DECADQN_PROM_SD_DIR"] = str(self.sd_dir)
        ports: list[int] = []  # distinct: free_port() may hand out the same one twice
        while len(ports) < 7:
            port = free_port()
            if port not in ports:
                ports.append(port)
        self.dashboard_port, self.metrics_port = ports[1], ports[6]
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

    def submit(self, *entrypoint: str, timeout: float = 300, cwd: Path = ROOT) -> subprocess.CompletedProcess:
        return subprocess.run(
            [str(VENV_BIN / "ray"), "job", "submit", "--address", self.dashboard,
             "--runtime-env", str(ROOT / "deploy" / "ray" / "runtime_env.yaml"), "--working-dir", ".", "--",
             *entrypoint], cwd=cwd, env=self.env, capture_output=True, text=True, timeout=timeout)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)  # `ray start --block` stops what it started
            try:
                self.proc.wait(60)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(10)
        shutil.rmtree(self.temp, ignore_errors=True)
