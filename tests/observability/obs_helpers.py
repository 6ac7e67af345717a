"""Helpers for the observability tests: a real Prometheus server, dashboard queries."""
from __future__ import annotations

import json
from pathlib import Path
import re
import signal
import subprocess
import time
import urllib.error
import urllib.parse
import urllib.request

from ray_head import VENV_BIN, RayHead, free_port  # noqa: F401 (re-exported; tests in several folders share them)
import yaml

ROOT = Path(__file__).resolve().parents[2]
SHIPPED_CONFIG = ROOT / "deploy" / "prometheus" / "prometheus.yml"
DASHBOARD_DIR = ROOT / "deploy" / "grafana" / "dashboards"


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


