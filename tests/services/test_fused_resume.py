"""A fused run stopped between two chunks and resumed goes on exactly as an unbroken one: the
same curve rows (losses, returns, tests), the same final parameters."""
import json
import os
from pathlib import Path
import signal
import subprocess
import sys

import jax
import numpy as np
import pytest

from decadqn_core import config as C
from decadqn_core.curves import RunDir
from decadqn_core.presets import CONFIG_DIR
from services.launch import fused_run
from services.roles import checkpoint as ckpt

REPO = Path(__file__).resolve().parents[2]
OVERRIDES = ["train.total_timesteps=4096", "train.test_interval=1024", "train.log_interval=512",
             "run.progress_bar=false", "train.seed=2"]
NUMERIC = ("loss", "loss_u", "train_return", "q_mean", "grad_norm", "eps", "test_return", "test_win_rate")


def rows(path):
    return [json.loads(line) for line in (path / "curves.jsonl").read_text().splitlines()]


def same_rows(got, want):
    assert [(r["kind"], r["env_steps"], r["grad_steps"]) for r in got] == \
        [(r["kind"], r["env_steps"], r["grad_steps"]) for r in want]
    for g, w in zip(got, want):
        for k in NUMERIC:
            if k in w:
                np.testing.assert_allclose(g[k], w[k], rtol=1e-5, atol=1e-6, err_msg=f"{k} at {w['env_steps']}")


def stopping_after(chunks: int):
    """FusedTrainer.train that asks for the stop a Ctrl-C asks for after its `chunks`-th chunk."""
    from decadqn_core.fused import FusedTrainer

    real_train = FusedTrainer.train

    def train(self, *a, on_chunk=None, **k):
        seen = []

        def stopping(state):
            if on_chunk is not None:
                on_chunk(state)
            seen.append(1)
            if len(seen) == chunks:
                self.request_stop()
        return real_train(self, *a, on_chunk=stopping, **k)
    return train


@pytest.mark.slow  # two training runs
def test_a_stopped_and_resumed_fused_run_equals_an_unbroken_one(tmp_path, monkeypatch):
    cfg = C.load(CONFIG_DIR / "smoke" / "matrix_climb.yaml", OVERRIDES)
    whole = RunDir(tmp_path / "whole")
    whole.write_config(cfg)
    fused_run.train(cfg, whole)

    broken = RunDir(tmp_path / "broken")
    broken.write_config(cfg)
    from decadqn_core.fused import FusedTrainer
    real_train = FusedTrainer.train
    monkeypatch.setattr(FusedTrainer, "train", stopping_after(3))
    first = fused_run.train(cfg, broken)
    monkeypatch.setattr(FusedTrainer, "train", real_train)
    assert first["interrupted"] and not first["completed"] and first["env_steps"] == 3 * 512
    assert ckpt.list_checkpoints(broken.path / "checkpoints" / "fused")
    second = fused_run.train(cfg, broken, resume=broken.path)
    assert second["completed"] and second["env_steps"] == 4096
    same_rows(rows(broken.path), rows(whole.path))
    # The final parameters, bit for bit.
    template = FusedTrainer(cfg).learner.init(jax.random.PRNGKey(0))
    a = ckpt.load_latest(whole.path / "checkpoints" / "learner", template)[0]
    b = ckpt.load_latest(broken.path / "checkpoints" / "learner", template)[0]
    assert ckpt.digest(a.params) == ckpt.digest(b.params)


@pytest.mark.slow  # a training run
def test_save_interval_keeps_the_newest_learner_states_as_the_run_goes(tmp_path):
    cfg = C.load(CONFIG_DIR / "smoke" / "matrix_climb.yaml", [*OVERRIDES, "train.save_interval=1024"])
    run = RunDir(tmp_path / "run")
    run.write_config(cfg)
    seen = []
    from decadqn_core.fused import FusedTrainer
    real_train = FusedTrainer.train

    def watching(self, *a, on_chunk=None, **k):
        def look(state):
            on_chunk(state)
            seen.append([p.name for p in ckpt.list_checkpoints(run.path / "checkpoints" / "learner")])
        return real_train(self, *a, on_chunk=look, **k)

    import unittest.mock
    with unittest.mock.patch.object(FusedTrainer, "train", watching):
        summary = fused_run.train(cfg, run)
    # Saved every 1024 env steps (two 512-step chunks) as it went, the newest two kept.
    assert [len(x) for x in seen] == [0, 1, 1, 2, 2, 2, 2, 2]
    final = ckpt.list_checkpoints(run.path / "checkpoints" / "learner")
    assert final[-1].name == f"ckpt-{summary['grad_steps']:010d}.msgpack"


@pytest.mark.subprocess  # the CLI, stopped by a real SIGINT, then --resume
def test_ctrl_c_of_a_fused_run_saves_it_and_train_resume_finishes_it(tmp_path):
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=str(REPO))
    cmd = [sys.executable, "-m", "services.cli", "train", "--mode", "fused", "--config",
           str(CONFIG_DIR / "smoke" / "matrix_climb.yaml"), "--set", "train.total_timesteps=204800",
           "--set", "train.log_interval=512", "--set", f"run.run_dir={tmp_path}", "--set", "run.progress_bar=false"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env, cwd=REPO)
    out = []
    for line in proc.stdout:  # held: the signal goes only once training is under way
        out.append(line)
        if line.startswith("metrics:") or '"kind"' in line or len(out) > 200:
            break
    run_dir = next(Path(line.split()[-1]) for line in out if line.startswith("run directory:"))
    import time
    deadline = time.monotonic() + 300
    while not (run_dir / "curves.jsonl").exists() and time.monotonic() < deadline:
        time.sleep(0.2)
    assert (run_dir / "curves.jsonl").exists(), "".join(out)
    proc.send_signal(signal.SIGINT)
    rest, _ = proc.communicate(timeout=300)
    text = "".join(out) + rest
    assert proc.returncode == 130, text[-3000:]
    assert "resume with: decadqn train --resume" in text and "Traceback" not in text, text[-3000:]
    steps = json.loads((run_dir / "summary.json").read_text())["env_steps"]
    assert 0 < steps < 204800
    done = subprocess.run([sys.executable, "-m", "services.cli", "train", "--resume", str(run_dir), "--set",
                           "train.total_timesteps=204800"], capture_output=True, text=True, env=env, cwd=REPO,
                          timeout=600)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    assert json.loads((run_dir / "summary.json").read_text())["env_steps"] == 204800
    kinds = [(r["kind"], r["env_steps"]) for r in rows(run_dir)]
    assert len(kinds) == len(set(kinds))  # no row twice: the resumed session carried on, not over


@pytest.mark.slow  # two vmapped training runs
@pytest.mark.subprocess  # the CLI resumes them
def test_a_stopped_vmapped_run_resumed_from_any_seeds_directory_equals_an_unbroken_one(tmp_path, monkeypatch):
    # Two vmapped seeds: the stop saves the whole state in the first seed's directory, and
    # `decadqn train --resume` of the *second* seed's directory carries both on.
    from decadqn_core.fused import FusedTrainer, seed_config

    cfg = C.load(CONFIG_DIR / "smoke" / "matrix_climb.yaml", [*OVERRIDES, "train.num_seeds=2"])

    def dirs(name):
        out = []
        for i in range(2):
            r = RunDir(tmp_path / name / f"s{i}")
            r.write_config(seed_config(cfg, i))
            out.append(r)
        return out

    whole = dirs("whole")
    fused_run.train(cfg, whole)
    broken = dirs("broken")
    real_train = FusedTrainer.train
    monkeypatch.setattr(FusedTrainer, "train", stopping_after(3))
    first = fused_run.train(cfg, broken)
    monkeypatch.setattr(FusedTrainer, "train", real_train)
    assert all(s["interrupted"] and s["env_steps"] == 3 * 512 for s in first)
    assert ckpt.list_checkpoints(broken[0].path / "checkpoints" / "fused")
    assert fused_run.read_group(broken[1].path) == [r.path.resolve() for r in broken]
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=str(REPO))
    done = subprocess.run([sys.executable, "-m", "services.cli", "train", "--resume", str(broken[1].path),
                           "--no-progress"], capture_output=True, text=True, env=env, cwd=REPO, timeout=600)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    assert "resuming from" in done.stdout
    for b, w in zip(broken, whole):
        assert json.loads((b.path / "summary.json").read_text())["completed"]
        same_rows(rows(b.path), rows(w.path))
    template = FusedTrainer(seed_config(cfg, 0)).learner.init(jax.random.PRNGKey(0))
    for b, w in zip(broken, whole):
        a = ckpt.load_latest(w.path / "checkpoints" / "learner", template)[0]
        c = ckpt.load_latest(b.path / "checkpoints" / "learner", template)[0]
        assert ckpt.digest(a.params) == ckpt.digest(c.params)


@pytest.mark.slow  # training runs
@pytest.mark.parametrize("when", ["building the trainer", "compiling the init program"])
def test_a_stop_asked_before_training_starts_stops_after_the_first_chunk_with_its_state(tmp_path, monkeypatch, when):
    # A sweep's stop (ray.cancel interrupts the task's main thread) can come at any moment:
    # before the trainer exists, or while its init program compiles (the flag was reset after).
    from decadqn_core.fused import FusedTrainer

    cfg = C.load(CONFIG_DIR / "smoke" / "matrix_climb.yaml", OVERRIDES)
    run = RunDir(tmp_path / "run")
    run.write_config(cfg)
    name = "__init__" if when == "building the trainer" else "init"
    real = getattr(FusedTrainer, name)

    def interrupted(self, *a, **k):
        os.kill(os.getpid(), signal.SIGINT)  # handled at once, on this (the main) thread
        return real(self, *a, **k)

    monkeypatch.setattr(FusedTrainer, name, interrupted)
    summary = fused_run.train(cfg, run)
    assert summary["interrupted"] and summary["env_steps"] == 512, summary
    assert fused_run.has_resume_state(run.path)


@pytest.mark.slow  # training runs
def test_a_run_started_again_drops_an_older_attempts_resume_state_and_a_resume_cuts_rows_logged_after_it(
        tmp_path, monkeypatch, capsys):
    from decadqn_core.fused import FusedTrainer

    cfg = C.load(CONFIG_DIR / "smoke" / "matrix_climb.yaml", OVERRIDES)
    path = tmp_path / "run"
    real_train = FusedTrainer.train
    monkeypatch.setattr(FusedTrainer, "train", stopping_after(5))
    fused_run.train_into(cfg, path)  # an attempt stopped at 5 chunks: its state at 2560 env steps
    monkeypatch.setattr(FusedTrainer, "train", stopping_after(2))
    fused_run.train_into(cfg, path)  # started again from nothing (not resumed), stopped at 2 chunks
    states = ckpt.list_checkpoints(path / "checkpoints" / "fused")
    assert len(states) == 1 and json.loads((path / "summary.json").read_text())["env_steps"] == 1024
    # Rows logged after the state was taken (a crash between the row and the save) are cut on resume.
    with (path / "curves.jsonl").open("a") as f:
        f.write(json.dumps({"kind": "train", "env_steps": 1536, "grad_steps": 1}) + "\n")
    monkeypatch.setattr(FusedTrainer, "train", real_train)
    capsys.readouterr()
    summary = fused_run.train_into(cfg, path, resume=True)
    assert "(1024 env steps)" in capsys.readouterr().out  # this attempt's state, not the older one's
    assert summary["completed"] and summary["env_steps"] == 4096
    steps = [r["env_steps"] for r in rows(path) if r["kind"] == "train"]
    assert steps == list(range(512, 4097, 512)), steps
