"""The W&B and TensorBoard loggers log exactly the curve rows, and a run records where its
code came from (provenance.json)."""
from __future__ import annotations

import json
from pathlib import Path
import subprocess

from logger_readback import assert_logged, tensorboard_texts, wandb_offline_runs
import pytest

from decadqn_core import config as C
from decadqn_core import loggers, provenance
from decadqn_core.curves import RunDir
from decadqn_core.presets import CONFIG_DIR

REPO = Path(__file__).resolve().parents[2]
CLIMB = CONFIG_DIR / "smoke" / "matrix_climb.yaml"
BOTH = ["logging.wandb=true", "logging.tensorboard=true"]


@pytest.fixture(autouse=True)
def offline_wandb(tmp_path, monkeypatch):
    # Whatever W&B writes outside the run directory stays in the test's directory.
    for var in ("WANDB_DIR", "WANDB_CONFIG_DIR", "WANDB_CACHE_DIR", "WANDB_DATA_DIR"):
        monkeypatch.setenv(var, str(tmp_path / "wandb-home"))
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.delenv("WANDB_API_KEY", raising=False)


def head_commit() -> str:
    return subprocess.run(["git", "-C", str(REPO), "rev-parse", "HEAD"], capture_output=True, text=True,
                          check=True).stdout.strip()


def test_scalars_of_a_row():
    row = {"kind": "train", "env_steps": 512, "grad_steps": 3, "loss": 0.5, "loss_q": [0.25, 0.75],
           "policy_lag_mean": None, "residual": [1.0, None], "note": "x"}
    assert loggers.scalars(row) == {"train/grad_steps": 3.0, "train/loss": 0.5, "train/loss_q_0": 0.25,
                                    "train/loss_q_1": 0.75, "train/residual_0": 1.0}


def test_logging_section_defaults_and_bad_values_name_the_field():
    lc = C.load(CLIMB).logging
    assert (lc.wandb, lc.tensorboard, lc.wandb_mode, lc.wandb_project) == (False, False, "offline", "decadqn")
    assert C.load(CLIMB, ["logging.wandb=true", "logging.wandb_mode=online"]).logging.wandb_mode == "online"
    with pytest.raises(C.ConfigError, match=r"logging.wandb_mode: 'cloud' is not one of \['offline'"):
        C.load(CLIMB, ["logging.wandb_mode=cloud"])
    with pytest.raises(C.ConfigError, match="logging.tensorboard: expected true/false"):
        C.load(CLIMB, ["logging.tensorboard=yes please"])
    with pytest.raises(C.ConfigError, match="unknown key logging.wandb_projet"):
        C.load(CLIMB, ["logging.wandb_projet=x"])


def test_missing_package_names_the_field(monkeypatch):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "wandb" else real(name, *a))
    lc = C.load(CLIMB, BOTH).logging
    with pytest.raises(C.ConfigError, match=r"logging.wandb: true needs the wandb package.*decadqn\[logging\]"):
        loggers.check_available(lc)
    loggers.check_available(C.load(CLIMB, ["logging.tensorboard=true"]).logging)
    # Disabled W&B needs no package.
    loggers.check_available(C.load(CLIMB, ["logging.wandb=true", "logging.wandb_mode=disabled"]).logging)


@pytest.mark.slow  # a training program or long wait: make test, not make check
def test_fused_run_logs_its_curve_rows_and_provenance(tmp_path):
    from services.launch.fused_run import train

    before = head_commit()
    cfg = C.load(CLIMB, [*BOTH, f"run.run_dir={tmp_path / 'runs'}", "train.total_timesteps=10240",
                         "run.progress_bar=false"])
    run = RunDir.create(cfg, "fused")
    train(cfg, run)
    assert run.sinks == []  # closed at the end
    rows = run.read_curves()
    assert {r["kind"] for r in rows} == {"train", "test"}
    assert any("loss_q" in r for r in rows), "no row with the per-agent losses"

    (wb,) = wandb_offline_runs(run.path)
    assert wb["exited"]
    assert_logged(run.path, rows, [wb["history"]])

    prov = json.loads((run.path / provenance.FILE).read_text())
    assert prov["git"]["commit"] in (before, head_commit())  # someone may commit meanwhile
    assert prov["git"]["root"] == str(REPO) and isinstance(prov["git"]["dirty"], bool)
    assert prov["decadqn_version"] == "0.1.0" and prov["mode"] == "fused" and prov["session"] == 1
    assert prov["versions"]["jax"] and prov["python"] and prov["host"] and prov["command"]
    # The same record goes with the W&B run and into TensorBoard.
    assert wb["name"] == wb["group"] == run.path.name
    assert wb["config"]["provenance"]["git"] == prov["git"]
    assert wb["config"]["train"]["total_timesteps"] == 10240 and wb["config"]["logging"]["wandb"] is True
    assert prov["git"]["commit"][:12] in wb["notes"]
    texts = tensorboard_texts(run.path / "tensorboard")
    assert prov["git"]["commit"] in texts["provenance"] and "matrix_game" in texts["config"]


def test_resumed_session_logs_every_row_even_when_env_steps_go_back(tmp_path):
    """The evaluator's test rows come after later train rows, and a resumed distributed run
    restarts at its checkpoint's env steps: W&B must keep those rows (its own step would drop
    them) and TensorBoard too."""
    cfg = C.load(CLIMB, [*BOTH, f"run.run_dir={tmp_path / 'runs'}"])
    run = RunDir.create(cfg, "local")
    sessions = [
        [{"kind": "train", "env_steps": 1024, "loss": 1.0, "loss_q": [0.5, 0.25]},
         {"kind": "test", "env_steps": 0, "test_return": -3.0},
         {"kind": "train", "env_steps": 2048, "loss": 0.75, "loss_q": [0.4, 0.2], "policy_lag_mean": None}],
        [{"kind": "train", "env_steps": 1536, "loss": 0.7, "loss_q": [0.3, 0.1]},
         {"kind": "test", "env_steps": 2048, "test_return": 5.0}],
    ]
    for rows in sessions:
        run.begin(cfg, "local")
        for row in rows:
            run.log(row)
        run.end()
    runs = wandb_offline_runs(run.path)
    assert all(r["exited"] for r in runs)
    assert [r["name"] for r in runs] == [run.path.name, f"{run.path.name}-session2"]
    assert {r["group"] for r in runs} == {run.path.name}
    assert len({r["id"] for r in runs}) == 2
    assert_logged(run.path, run.read_curves(), [r["history"] for r in runs])
    prov = json.loads((run.path / provenance.FILE).read_text())
    assert prov["session"] == 2 and [p["session"] for p in prov["previous"]] == [1]


def test_a_failing_logger_is_dropped_and_the_curve_kept(tmp_path):
    class Broken:
        closed = False

        def log(self, row):
            raise OSError("disk full")

        def close(self):
            Broken.closed = True

    run = RunDir(tmp_path / "run")
    run.sinks = [Broken()]
    run.log({"kind": "train", "env_steps": 1, "loss": 1.0})
    run.log({"kind": "train", "env_steps": 2, "loss": 0.5})
    assert run.sinks == [] and Broken.closed
    assert [r["env_steps"] for r in run.read_curves()] == [1, 2]


def test_provenance_outside_a_checkout_says_why(tmp_path, monkeypatch):
    monkeypatch.setattr(provenance, "SOURCE_ROOT", tmp_path)
    rec = provenance.collect("fused")
    assert rec["git"]["commit"] is None and "not a usable git checkout" in rec["git"]["reason"]
    assert rec["decadqn_version"] == "0.1.0"
    # A package inside some other repository (a venv in a project) is not that repository's code.
    monkeypatch.setattr(provenance, "SOURCE_ROOT", REPO / "decadqn_core")
    rec = provenance.collect("fused")
    assert rec["git"]["commit"] is None and "not its root" in rec["git"]["reason"]
