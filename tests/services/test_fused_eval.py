"""A fused run keeps what it learned (checkpoints/learner/, the learner checkpoint format of every
mode) and `decadqn eval` plays it again: the loaded parameters are the trained ones bit for
bit, and eval's numbers are the exact payoffs of the greedy joint action on the climbing game."""
import json

import jax
import numpy as np
import pytest

from decadqn_core import config as C
from decadqn_core.fused import FusedTrainer
from decadqn_core.presets import CONFIG_DIR
from services.launch import eval_cli
from services.launch.fused_run import train_into
from services.roles import checkpoint as ckpt

PAYOFF = np.array([[11, -30, 0], [-30, 7, 6], [0, 0, 5]], float)


@pytest.fixture(scope="module")
def saved_run(tmp_path_factory):
    path = tmp_path_factory.mktemp("run")
    cfg = C.load(CONFIG_DIR / "smoke" / "matrix_climb.yaml",
                 ["train.total_timesteps=4096", "train.test_interval=2048", "train.log_interval=1024",
                  "run.progress_bar=false"])
    summary = train_into(cfg, path)
    return path, cfg, summary


@pytest.mark.slow  # a training program
def test_a_fused_run_saves_its_learner_state_and_it_loads_back_bit_for_bit(saved_run):
    path, cfg, summary = saved_run
    files = ckpt.list_checkpoints(path / "checkpoints" / "learner")
    assert len(files) == 1 and files[0].name == f"ckpt-{summary['grad_steps']:010d}.msgpack"
    trainer = FusedTrainer(C.load(path / "config.yaml"))
    template = trainer.learner.init(jax.random.PRNGKey(1))
    train, _, counters, config_yaml, _ = ckpt.load_latest(path / "checkpoints" / "learner", template)
    assert counters == {"grad_steps": summary["grad_steps"], "env_steps": summary["env_steps"]}
    assert config_yaml == (path / "config.yaml").read_text()
    assert ckpt.digest(train.params) != ckpt.digest(template.params)  # not the fresh init
    # The same greedy actions: the run's own last test and the loaded policy's, on the same key.
    last = json.loads((path / "curves.jsonl").read_text().splitlines()[-1])
    assert last["kind"] == "test"
    from decadqn_core.fused import eval_key
    again = jax.device_get(trainer.evaluate(train.params["agent"], eval_key(cfg, last["env_steps"])))
    assert float(again["test_return"]) == last["test_return"]


@pytest.mark.slow  # a training program
def test_eval_reports_the_greedy_payoff_exactly_beside_the_random_policy(saved_run, capsys):
    path, _, _ = saved_run
    out = eval_cli.evaluate_run(path, episodes=64, seed=3)
    g, r = out["greedy"], out["random"]
    # A one-step game and a greedy policy: every episode plays the same joint action, whose
    # payoff is one of the table's, with no spread.
    assert g["return"] in set(PAYOFF.ravel()) and g["return_std"] == 0.0
    assert g["return_ci95"] == [g["return"], g["return"]]
    # The random policy's mean payoff is the table's mean, within its interval.
    assert r["return_ci95"][0] <= PAYOFF.mean() <= r["return_ci95"][1] and r["return_std"] > 0
    assert out["episodes"] == 64 and out["env_steps"] == 4096
    assert eval_cli.evaluate_run(path, episodes=64, seed=3) == out  # seeded: the same episodes
    assert eval_cli.main([str(path), "--episodes", "64", "--seed", "3", "--json"]) == 0
    assert json.loads(capsys.readouterr().out) == json.loads(json.dumps(out))


def test_eval_of_a_directory_without_a_run_says_so(tmp_path, capsys):
    assert eval_cli.main([str(tmp_path)]) == 2
    assert "no config.yaml" in capsys.readouterr().err


@pytest.mark.slow  # a training program
def test_eval_of_a_dpomdp_run_gives_its_exact_value_and_pbp_certificate(tmp_path):
    from decadqn_core.envs.dpomdp import load_model
    from decadqn_core.envs.dpomdp_eval import neural_policy
    from decadqn_core.tabular.dapi import certify

    cfg = C.load(CONFIG_DIR / "smoke" / "dpomdp_dectiger.yaml",
                 ["train.total_timesteps=1920", "run.progress_bar=false"])
    train_into(cfg, tmp_path)
    out = eval_cli.evaluate_run(tmp_path, episodes=16)
    x = out["exact"]
    trainer = FusedTrainer(C.load(tmp_path / "config.yaml"))
    train = ckpt.load_latest(tmp_path / "checkpoints" / "learner", trainer.learner.init(jax.random.PRNGKey(0)))[0]
    tiger = load_model("dectiger")
    cert = certify(tiger, neural_policy(trainer.agent, train.params["agent"], tiger, 3))
    assert (x["value"], x["pbp"], x["best_response_gains"]) == (cert.value, cert.certified, list(cert.gaps))
    assert x["dapi_best_of_20"] == pytest.approx(5.1908, abs=1e-3)  # Dec-Tiger h3's optimum
