"""services.observe.metrics: curve rows to metrics, the HTTP exporter, discovery files, config."""
from __future__ import annotations

import json
import subprocess
import sys
import urllib.request

from prometheus_client import generate_latest
from prometheus_client.parser import text_string_to_metric_families
import pytest

from decadqn_core import config as C
from decadqn_core import presets
from services.observe import metrics as M

pytestmark = pytest.mark.timeout(600)

LABELS = {"run": "r1", "algorithm": "dec_adqn", "environment": "matrix_game", "seed": "3"}


def samples(registry) -> dict[str, float]:
    """{sample name: value} of a registry's one label set, parsed from the exposition text."""
    out = {}
    for family in text_string_to_metric_families(generate_latest(registry).decode()):
        for s in family.samples:
            assert s.labels == LABELS, s
            out[s.name] = s.value
    return out


def train_row(env_steps, grad_steps, **kw):
    return {"kind": "train", "env_steps": env_steps, "grad_steps": grad_steps, "episodes": 4.0, "eps": 0.5,
            "env_steps_per_s": 100.0, "train_return": 1.5, "loss": 3.0, "loss_u": 1.0,
            "loss_q": [0.5, 1.5], "residual": [1.0, 3.0], **kw}


def test_rows_become_gauges_and_counters():
    m = M.RunMetrics(LABELS)
    before = samples(m.registry)
    # Counters start at zero; gauges do not exist before their first value.
    assert before["decadqn_env_steps_total"] == 0 and before["decadqn_learner_updates_total"] == 0
    assert "decadqn_test_return" not in before and "decadqn_loss_q" not in before

    m.observe_row(train_row(512, 6))
    m.observe_row(train_row(1024, 14, train_return=float("nan")))  # NaN keeps the previous value
    m.observe_row({"kind": "test", "env_steps": 1024, "grad_steps": 14, "test_return": 5.0,
                   "test_shaped_return": 0.0, "test_win_rate": 0.25})
    s = samples(m.registry)
    assert s["decadqn_env_steps_total"] == 1024      # cumulative rows, counted once
    assert s["decadqn_learner_updates_total"] == 14
    assert s["decadqn_episodes_total"] == 8
    assert s["decadqn_train_return"] == 1.5
    assert s["decadqn_loss_q"] == 1.0 and s["decadqn_loss_q_max"] == 1.5
    assert s["decadqn_projection_residual"] == 2.0 and s["decadqn_projection_residual_max"] == 3.0
    assert s["decadqn_test_return"] == 5.0 and s["decadqn_test_win_rate"] == 0.25
    assert s["decadqn_test_env_steps"] == 1024
    assert s["decadqn_epsilon"] == 0.5 and s["decadqn_env_steps_per_second"] == 100.0

    # The distributed roles count as they go; rows after that do not count the same steps twice.
    m.inc_env_steps(100)
    m.inc_updates(2)
    m.observe_row(train_row(1124, 16))
    m.set_param_version(7)
    m.set_staleness(2)
    m.inc_params_published()
    s = samples(m.registry)
    assert s["decadqn_env_steps_total"] == 1124 and s["decadqn_learner_updates_total"] == 16
    assert s["decadqn_param_version"] == 7 and s["decadqn_param_staleness_versions"] == 2
    assert s["decadqn_params_published_total"] == 1


def test_each_role_exports_what_it_owns():
    roles = {role: M.RunMetrics(LABELS, role=role) for role in M.ROLE_METRICS}
    # Every metric has an exporter in the distributed modes as in the fused one.
    assert set().union(*(M.ROLE_METRICS[r] for r in M.ROLE_METRICS if r != "fused")) == M.metric_names()
    # Each counter has one kind of owner among the distributed roles.
    for m in M.RUN_METRICS:
        if m.kind == "counter":
            owners = [r for r in M.ROLE_METRICS if r != "fused" and m.name in M.ROLE_METRICS[r]]
            assert len(owners) == 1, (m.name, owners)
    driver, actor, learner = roles["driver"], roles["actor"], roles["learner"]
    driver.observe_row(train_row(512, 6))
    driver.observe_row({"kind": "test", "env_steps": 512, "test_return": 2.0})
    s = samples(driver.registry)
    assert "decadqn_env_steps_total" not in s and "decadqn_learner_updates_total" not in s
    assert s["decadqn_train_return"] == 1.5 and s["decadqn_test_return"] == 2.0 and s["decadqn_loss_q_max"] == 1.5
    actor.inc_env_steps(128)
    actor.inc_episodes(3)
    actor.set_epsilon(0.25)
    actor.inc_updates(5)  # not an actor's: ignored
    s = samples(actor.registry)
    assert s["decadqn_env_steps_total"] == 128 and s["decadqn_episodes_total"] == 3 and s["decadqn_epsilon"] == 0.25
    assert "decadqn_learner_updates_total" not in s
    learner.inc_updates(4)
    learner.inc_data_wait(0.5)
    learner.set_sample_age(3.5)
    learner.inc_params_published()
    s = samples(learner.registry)
    assert s["decadqn_learner_updates_total"] == 4 and s["decadqn_learner_data_wait_seconds_total"] == 0.5
    assert s["decadqn_learner_sample_age_updates"] == 3.5 and s["decadqn_params_published_total"] == 1
    assert "decadqn_env_steps_total" not in s
    with pytest.raises(ValueError, match="unknown metrics role"):
        M.RunMetrics(LABELS, role="critic")


def test_role_ports(tmp_path):
    mc = M.MetricsConfig(port=9400, learner_port=9401, actor_port=9410, evaluator_port=9402, replay_port=9403)
    assert [M.port_for(mc, "driver"), M.port_for(mc, "fused"), M.port_for(mc, "learner"),
            M.port_for(mc, "evaluator"), M.port_for(mc, "replay")] == [9400, 9400, 9401, 9402, 9403]
    assert [M.port_for(mc, "actor", i) for i in range(3)] == [9410, 9411, 9412]
    assert M.port_for(M.MetricsConfig(), "actor", 5) == 0
    bad = C.load(presets.resolve("smoke/matrix_climb"), ["services.metrics.actor_port=70000"])
    with pytest.raises(C.ConfigError, match=r"services\.metrics\.actor_port"):
        M.parse_config(bad)
    served = M.ServedMetrics(M.RunLabels(**LABELS), M.MetricsConfig(sd_dir=str(tmp_path)), role="actor", index=3)
    try:
        assert ".actor3." in served.target.path.name
        # A fixed port that is taken falls back to a free one (announced by its file).
        taken = M.MetricsConfig(sd_dir=str(tmp_path), learner_port=served.port)
        second = M.ServedMetrics(M.RunLabels(**LABELS), taken, role="learner")
        try:
            assert second.port not in (0, served.port)
            assert json.loads(second.target.path.read_text())[0]["targets"] == [f"127.0.0.1:{second.port}"]
        finally:
            second.close()
    finally:
        served.close()


def test_names_follow_prometheus_conventions():
    names = M.metric_names()
    assert len(names) == len(M.RUN_METRICS)
    for m in M.RUN_METRICS:
        assert m.name.startswith("decadqn_")
        assert m.name.endswith("_total") == (m.kind == "counter"), m.name
        assert not m.name.startswith("decadqn_replay_"), "replay names belong to services/replay/metrics.py"
    exported = {s.name for f in text_string_to_metric_families(
        generate_latest(M.RunMetrics(LABELS).registry).decode()) for s in f.samples}
    assert {m.name for m in M.RUN_METRICS if m.kind == "counter"} <= exported
    # Every family has exactly the four run labels.
    for family in M.RunMetrics(LABELS).registry.collect():
        for s in family.samples:
            assert set(s.labels) == set(M.LABELS)


def test_exporter_and_discovery_file(tmp_path):
    sd = tmp_path / "sd"
    mc = M.MetricsConfig(sd_dir=str(sd))
    served = M.ServedMetrics(M.RunLabels(**LABELS), mc, role="fused")
    try:
        served.observe_row(train_row(64, 1))
        # A generous limit: the answer comes as soon as the exporter thread gets to run.
        text = urllib.request.urlopen(f"http://127.0.0.1:{served.port}/metrics", timeout=60).read().decode()
        assert 'decadqn_env_steps_total{algorithm="dec_adqn",environment="matrix_game",run="r1",seed="3"} 64.0' in text
        files = list(sd.glob("*.json"))
        assert files == [served.target.path]
        assert json.loads(files[0].read_text()) == [{"targets": [f"127.0.0.1:{served.port}"], "labels": LABELS}]
        assert M.read_targets(sd) == json.loads(files[0].read_text())
    finally:
        served.close()
    assert list(sd.glob("*.json")) == []
    with pytest.raises(OSError):
        urllib.request.urlopen(f"http://127.0.0.1:{served.port}/metrics", timeout=2)


@pytest.mark.subprocess  # a Python process that registers a target and dies
def test_stale_discovery_files_of_dead_processes_are_pruned(tmp_path):
    sd = tmp_path / "sd"
    code = ("import sys; from services.observe import metrics as M; "
            "t = M.register_target(sys.argv[1], '127.0.0.1', 9999, "
            "{'run': 'gone', 'algorithm': 'a', 'environment': 'e', 'seed': '0'}, 'actor'); "
            "print(t.path, flush=True)")  # flushed: os._exit would drop a buffered line
    # The child exits without removing its file (as a killed process would: os._exit skips atexit).
    out = subprocess.run([sys.executable, "-c", code + "; import os; os._exit(0)", str(sd)],
                         capture_output=True, text=True, timeout=300, check=True)
    assert out.stdout.strip().endswith(".json"), (out.stdout, out.stderr)
    left = sd / out.stdout.strip().split("/")[-1]
    assert left.is_file()
    mine = M.register_target(sd, "127.0.0.1", 9998, LABELS, "learner")
    try:
        assert not left.exists(), "a new target file prunes the files of dead processes"
        assert mine.path.exists()
    finally:
        mine.remove()


def test_metrics_config_from_yaml_and_environment(tmp_path, monkeypatch):
    monkeypatch.delenv("DECADQN_PROM_SD_DIR", raising=False)
    cfg = C.load(presets.resolve("smoke/matrix_climb"), [f"run.run_dir={tmp_path}"])
    mc = M.parse_config(cfg)
    assert mc.enabled and mc.host == "127.0.0.1" and mc.port == 0
    assert mc.sd_dir == M.DEFAULT_SD_DIR
    cfg2 = C.load(presets.resolve("smoke/matrix_climb"), ["services.metrics.port=9400",
                                                           "services.metrics.linger_s=1.5"])
    assert M.parse_config(cfg2).port == 9400 and M.parse_config(cfg2).linger_s == 1.5
    monkeypatch.setenv("DECADQN_PROM_SD_DIR", str(tmp_path / "elsewhere"))
    monkeypatch.setenv("DECADQN_METRICS", "0")
    mc = M.parse_config(cfg2)
    assert mc.sd_dir == str(tmp_path / "elsewhere") and not mc.enabled
    assert M.serve_run_metrics(cfg2, "r", "fused") is None
    bad = C.load(presets.resolve("smoke/matrix_climb"), ["services.metrics.prot=1"])
    with pytest.raises(C.ConfigError, match=r"services\.metrics\.prot"):
        M.parse_config(bad)
    monkeypatch.setenv("DECADQN_METRICS", "maybe")
    with pytest.raises(C.ConfigError, match="DECADQN_METRICS"):
        M.parse_config(cfg)


def test_wildcard_binds_advertise_a_scrapable_address(tmp_path, monkeypatch):
    t = M.register_target(tmp_path, "0.0.0.0", 9100, LABELS, "actor")
    try:
        (target,) = json.loads(t.path.read_text())[0]["targets"]
        assert not target.startswith("0.0.0.0") and target.endswith(":9100")
    finally:
        t.remove()
    monkeypatch.setenv("DECADQN_METRICS_ADVERTISE_HOST", "10.1.2.3")  # only written to a file, never contacted
    t = M.register_target(tmp_path, "0.0.0.0", 9100, LABELS, "actor")
    try:
        assert json.loads(t.path.read_text())[0]["targets"] == ["10.1.2.3:9100"]
    finally:
        t.remove()
