"""The shipped Grafana dashboards and Prometheus config: parse, and query only what the code exports."""
from __future__ import annotations

import shutil
import subprocess
import sys

from ci_deps import missing_dependency
from obs_helpers import (
    DASHBOARD_DIR,
    ROOT,
    SHIPPED_CONFIG,
    dashboards,
    metric_names_in,
    panel_queries,
    panels,
    variable_queries,
)
import pytest
import yaml

from services.observe import metrics as M

pytestmark = pytest.mark.timeout(60)
GRAFANA = ROOT / "deploy" / "grafana"


def test_dashboards_are_generated_from_their_builder():
    r = subprocess.run([sys.executable, str(GRAFANA / "build_dashboards.py"), "--check"], capture_output=True,
                       text=True, timeout=30)
    assert r.returncode == 0, r.stderr


def test_every_query_uses_exported_metric_names_and_the_variables():
    exported = M.all_exported_names()
    used = set()
    boards = dashboards()
    assert len(boards) >= 2
    for name, board in boards.items():
        queries = panel_queries(board)
        assert queries, name
        for title, expr in queries:
            names = metric_names_in(expr)
            assert names, (name, title, expr)
            unknown = names - exported
            assert not unknown, f"{name} / {title}: {sorted(unknown)} is not exported by the code"
            for var in ("$run", "$algorithm", "$environment"):
                assert var in expr, (name, title, expr)
            used |= names
        for _var, definition in variable_queries(board):
            assert metric_names_in(definition) <= exported, definition
    # What the issue asks the dashboards to show.
    wanted = {"decadqn_test_return", "decadqn_test_win_rate", "decadqn_env_steps_total", "decadqn_loss_u",
              "decadqn_loss_q", "decadqn_env_steps_per_second", "decadqn_learner_updates_total",
              "decadqn_replay_size", "decadqn_replay_max_size", "decadqn_replay_inserted_sequences_total",
              "decadqn_replay_sampled_sequences_total", "decadqn_replay_rate_limiter_blocked_seconds_total",
              "decadqn_param_version", "decadqn_param_staleness_versions", "decadqn_projection_residual"}
    assert wanted <= used, sorted(wanted - used)


def test_test_return_is_plotted_against_env_steps_per_algorithm():
    board = dashboards()["decadqn-training.json"]
    xy = [p for p in panels(board) if p["type"] == "xychart"]
    by_y = {}
    for p in xy:
        (a, b) = p["targets"]
        assert a["format"] == b["format"] == "table"
        assert metric_names_in(a["expr"]) == {"decadqn_test_env_steps"}, p["title"]
        assert "by (environment, algorithm)" in a["expr"] and "by (environment, algorithm)" in b["expr"]
        (series,) = p["options"]["series"]
        x_name, y_name = series["x"]["matcher"]["options"], series["y"]["matcher"]["options"]
        ids = [t["id"] for t in p["transformations"]]
        assert ids == ["merge", "organize", "partitionByValues"], ids
        rename = p["transformations"][1]["options"]["renameByName"]
        # The x column is the env-steps query's value, the y column the other query's.
        assert rename == {"Value #A": x_name, "Value #B": y_name}
        assert p["transformations"][2]["options"]["fields"] == ["algorithm"]
        (name,) = metric_names_in(b["expr"])
        by_y[name] = p
    assert {"decadqn_test_return", "decadqn_test_win_rate"} <= set(by_y)


def test_counters_are_summed_over_the_processes_of_a_run():
    counters = {m.name for m in M.RUN_METRICS if m.kind == "counter"}
    for board in dashboards().values():
        for title, expr in panel_queries(board):
            for c in metric_names_in(expr) & counters:
                # max would show one actor's share of a distributed run's env steps.
                assert f"max by (run, algorithm, environment, seed) ({c}" not in expr, (title, expr)
                assert "sum by" in expr, (title, expr)


def test_variables_and_datasource_match_the_provisioning():
    ds = yaml.safe_load((GRAFANA / "provisioning" / "datasources" / "prometheus.yaml").read_text())
    (source,) = ds["datasources"]
    assert source["type"] == "prometheus" and source["url"].endswith(":9090")
    provider = yaml.safe_load((GRAFANA / "provisioning" / "dashboards" / "decadqn.yaml").read_text())
    assert provider["providers"][0]["type"] == "file" and provider["providers"][0]["options"]["path"]
    uids = set()
    for name, board in dashboards().items():
        assert board["uid"] not in uids
        uids.add(board["uid"])
        variables = {v["name"]: v for v in board["templating"]["list"]}
        assert {"run", "algorithm", "environment"} <= set(variables), name
        for v in variables.values():
            assert v["includeAll"] and v["multi"] and v["allValue"] == ".*"
            assert v["datasource"]["uid"] == source["uid"]
        ids = [p["id"] for p in panels(board)]
        assert len(ids) == len(set(ids)), f"{name}: duplicate panel ids"
        for p in panels(board):
            if p["type"] == "row":
                continue
            assert p["datasource"] == {"type": "prometheus", "uid": source["uid"]}, (name, p["title"])
            assert all(t["datasource"]["uid"] == source["uid"] for t in p["targets"])
            g = p["gridPos"]
            assert 0 <= g["x"] and g["x"] + g["w"] <= 24 and g["h"] > 0, (name, p["title"])
    assert {p.name for p in DASHBOARD_DIR.glob("*.json")} == set(dashboards())


def test_scrape_config_finds_runs_and_ray():
    cfg = yaml.safe_load(SHIPPED_CONFIG.read_text())
    jobs = {j["job_name"]: j for j in cfg["scrape_configs"]}
    run_job = jobs["decadqn"]
    assert run_job["honor_labels"] is True, "the runs' own run/algorithm/environment/seed labels must win"
    files = [f for sd in run_job["file_sd_configs"] for f in sd["files"]]
    assert f"{M.DEFAULT_SD_DIR}/*.json" in files, "the runs' default discovery directory"
    ray_files = [f for sd in jobs["ray"]["file_sd_configs"] for f in sd["files"]]
    assert "/tmp/ray/prom_metrics_service_discovery.json" in ray_files


@pytest.mark.prometheus
def test_promtool_accepts_the_shipped_scrape_config():
    promtool = shutil.which("promtool")
    if promtool is None:
        missing_dependency("promtool (Prometheus's config checker)",
                           "it comes with Debian's prometheus package: `sudo make prometheus`")
    r = subprocess.run([promtool, "check", "config", str(SHIPPED_CONFIG)], capture_output=True, text=True,
                       timeout=30)
    assert r.returncode == 0, r.stdout + r.stderr


def test_the_docs_list_every_exported_metric():
    text = (ROOT / "docs" / "observability.md").read_text()
    missing = [m.name for m in M.RUN_METRICS if f"`{m.name}`" not in text]
    assert not missing, f"docs/observability.md does not list {missing}"
