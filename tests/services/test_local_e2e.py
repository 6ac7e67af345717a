"""`decadqn train --mode local` for real: Ray on this machine, gRPC on 127.0.0.1, jaxmarl
SMAX 3m on its smoke preset. The run is interrupted like Ctrl-C in a terminal (SIGINT to
its whole process group), which must checkpoint and stop every role; `--resume` then
finishes it with continuous counters, and the greedy test return rises well above a
random policy's, as it does for the fused trainer on the same preset (docs/distributed.md
has both curves)."""
from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import threading

import jax
import pytest
from run_waits import log_tail, wait_for
from svc_helpers import DECADQN, REPO, read_rows, run_dirs, train_env

from decadqn_core import config as C
from decadqn_core.envs import make_env
from decadqn_core.rollout import episode_summary, init_carry, make_rollout
from decadqn_core.update import build
from services.launch import run_config as RC

pytestmark = [pytest.mark.slow, pytest.mark.timeout(2400)]

PRESET = "configs/smoke/smax_3m.yaml"
OVERRIDES = ["train.total_timesteps=40960", "train.test_interval=8192", "services.learner_checkpoint_interval_s=20"]
HOLD = 20480  # the first session stops taking env steps here; the resumed one finishes


def random_policy_return(cfg: C.Config, episodes_envs: int = 64) -> float:
    """Mean episodic return of uniformly random actions (ε = 1) on the same environment."""
    env = make_env(cfg.env)
    agent = build(cfg, env.spec).model.agent
    params = agent.init(jax.random.PRNGKey(0), env.spec.obs_shape)
    roll = jax.jit(make_rollout(env, agent, cfg, 3 * env.spec.max_steps))
    carry = init_carry(env, agent, jax.random.PRNGKey(1), episodes_envs)
    _, _, stats = roll(params, carry, 0, 1.0, jax.random.PRNGKey(2))
    s = jax.device_get(episode_summary(stats))
    return float(s["return_sum"] / s["episodes"])


def test_local_run_learns_survives_ctrl_c_and_resumes(tmp_path):
    env = train_env(tmp_path)
    runs = tmp_path / "runs"
    sets = [a for o in OVERRIDES + [f"run.run_dir={runs}"] for a in ("--set", o)]
    # Held at HOLD env steps, the run is still in flight when Ctrl-C comes, however fast
    # or slow this machine is.
    proc = subprocess.Popen([DECADQN, "train", "--mode", "local", "--config", PRESET, *sets,
                             "--hold-at-env-steps", str(HOLD)], cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    output: list[str] = []
    reader = threading.Thread(target=lambda: output.extend(proc.stdout), daemon=True)
    reader.start()
    run = None
    alive = lambda: proc.poll() is None
    tail = lambda: log_tail(run, output)
    try:
        run = wait_for(lambda: run_dirs(runs)[0] if runs.exists() and run_dirs(runs) else None, 300,
                       "the run directory", alive=alive, tail=tail)
        wait_for(lambda: any(r["env_steps"] >= 16384 for r in read_rows(run, "test")), 1200,
                 "a test row past 16384 env steps", alive=alive, tail=tail)
        wait_for(lambda: any("held at " in line for line in output), 600,
                 f"the run held at {HOLD} env steps", alive=alive, tail=tail)
        os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C in a terminal does
        wait_for(lambda: proc.poll() is not None, 900, "the run to checkpoint and exit after Ctrl-C", tail=tail)
        reader.join(timeout=60)
        out = "".join(output)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 130, tail()
    assert "resume with: decadqn train --resume" in out, out
    assert "upd=" in out and "sps=" in out and "ret=" in out, "no progress bar (env steps, updates, return, steps/s)"
    first = json.loads((run / "summary.json").read_text())
    assert first["interrupted"] and not first["completed"]
    cfg = C.load(run / "config.yaml")
    assert 0 < first["grad_steps"] < RC.target_grad_steps(cfg)
    # Ctrl-C checkpointed the learner at its last update and the replay with its contents.
    assert first["learner_checkpoint"].endswith(f"ckpt-{first['grad_steps']:010d}.msgpack")
    assert list((run / "checkpoints" / "replay" / "replay").glob("ckpt-*.npz"))
    for role in ("driver", "learner", "replay", "evaluator", "actor0", "actor1"):
        assert (run / "logs" / f"{role}.log").exists(), role

    done = subprocess.run([DECADQN, "train", "--resume", str(run), "--no-progress"], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stdout + done.stderr
    final = json.loads((run / "summary.json").read_text())
    assert final["completed"] and not final["interrupted"]
    assert final["env_steps"] == cfg.train.total_timesteps
    # Batches the learner had drawn but not applied when it stopped are given back to replay's
    # rate limiter when the restored learner starts, so the resumed run makes exactly the
    # fused trainer's number of updates.
    target = RC.target_grad_steps(cfg)
    assert final["grad_steps"] == target, (final["grad_steps"], target)
    learner_log = (run / "logs" / "learner.log").read_text()
    restored = re.findall(r"restored (\S+) at (\d+) gradient steps", learner_log)
    assert restored and int(restored[-1][1]) == first["grad_steps"]
    print("replay alignment on resume:", re.findall(r"rate limiter aligned to .*", learner_log))
    train = read_rows(run, "train")
    grads = [r["grad_steps"] for r in train]
    assert grads == sorted(grads), "gradient steps go backwards in the curve"
    assert all(k in train[-1] for k in ("loss", "train_return", "policy_lag_mean", "learner_wait_frac"))

    tests = read_rows(run, "test")
    assert [t["env_steps"] for t in tests] == sorted(t["env_steps"] for t in tests)
    assert tests[0]["env_steps"] == 0 and tests[-1]["env_steps"] == cfg.train.total_timesteps
    # Single-seed test returns are noisy (8 episodes): the last two tests together must be
    # well above a random policy and the untrained start (both about 1.5-1.8 here; the fused
    # trainer reaches 9.5 on this preset, docs/benchmarks.md).
    baseline = random_policy_return(cfg)
    late = sum(t["test_return"] for t in tests[-2:]) / 2
    assert late >= baseline + 1.5 and late >= tests[0]["test_return"] + 1.5, (baseline, tests)


def test_sigterm_stops_a_held_run_as_ctrl_c_does(tmp_path):
    """`kill PID`, `ray job stop` or a scheduler's preemption send SIGTERM to the driver
    alone: the run checkpoints every role and writes its summary, as on Ctrl-C."""
    env = train_env(tmp_path)
    runs = tmp_path / "runs"
    hold = 2048
    proc = subprocess.Popen([DECADQN, "train", "--mode", "local", "--config", "configs/smoke/matrix_climb.yaml",
                             "--set", f"run.run_dir={runs}", "--set", "train.total_timesteps=200000",
                             "--no-progress", "--hold-at-env-steps", str(hold)], cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    output: list[str] = []
    threading.Thread(target=lambda: output.extend(proc.stdout), daemon=True).start()
    tail = lambda: log_tail(run_dirs(runs)[0] if runs.exists() and run_dirs(runs) else None, output)
    try:
        wait_for(lambda: any("held at " in line for line in output), 600, f"the run held at {hold} env steps",
                 alive=lambda: proc.poll() is None, tail=tail)
        proc.send_signal(signal.SIGTERM)
        wait_for(lambda: proc.poll() is not None, 600, "the run to checkpoint and exit after SIGTERM", tail=tail)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 130, tail()
    (run,) = run_dirs(runs)
    summary = json.loads((run / "summary.json").read_text())
    assert summary["interrupted"] and not summary["completed"] and summary["env_steps"] <= hold
    assert summary["learner_checkpoint"] and list((run / "checkpoints" / "replay" / "replay").glob("ckpt-*.npz"))
    assert "SIGTERM: checkpointing and stopping every role" in (run / "logs" / "driver.log").read_text()
