"""Sweep files: validation before anything runs, run coordinates, and what a rerun skips."""
from __future__ import annotations

import json

from obs_helpers import ROOT
import pytest
import yaml

from decadqn_core import config as C
from decadqn_core.curves import RunDir
from services.launch import sweep as S

pytestmark = pytest.mark.timeout(120)
SWEEPS = ROOT / "configs" / "sweeps"


def write(tmp_path, **body):
    base = {"name": "t", "algorithms": ["dec_adqn", "vdn"], "seeds": [0, 1],
            "environments": {"climb": {"config": "smoke/matrix_climb"}}}
    path = tmp_path / "sweep.yaml"
    path.write_text(yaml.safe_dump({**base, **body}))
    return path


@pytest.mark.slow  # a training program or long wait: make test, not make check
def test_the_paper_sweeps_cover_the_papers_experiments(tmp_path):
    expected = {
        "paper_overcooked_v2.yaml": (5 * 5 * 5, {"cramped_room", "asymm_advantages", "coord_ring", "forced_coord",
                                                 "counter_circuit"}),
        "paper_smax.yaml": (5 * 9 * 5, {"3s_vs_5z", "2s3z", "3s5z_vs_3s6z", "3s5z", "6h_vs_8z", "smacv2_5_units",
                                        "smacv2_10_units", "5m_vs_6m", "10m_vs_11m"}),
        "paper_smax_ablation.yaml": (2 * 4 * 5 * 5, None),
        "ci.yaml": (2 * 1 * 2, {"climb"}),
    }
    for name, (n, envs) in expected.items():
        sc = S.load(SWEEPS / name, str(tmp_path / name))
        runs = S.plan(sc, SWEEPS / name)
        assert len(runs) == n, name
        if name.startswith("paper"):
            assert set(sc.algorithms) == set(C.ALGO_NAMES) and list(sc.seeds) == [0, 1, 2, 3, 4]
        if envs is not None:
            assert set(sc.environments) == envs
        assert len({r.path for r in runs}) == n
    # The presets' per-algorithm learning rates survive (Appendix E), and the layout is the right one.
    runs = {r.key: r for r in S.plan(S.load(SWEEPS / "paper_overcooked_v2.yaml", str(tmp_path / "o")),
                                      SWEEPS / "paper_overcooked_v2.yaml")}
    assert runs["coord_ring/dec_adqn/seed3"].config["train"]["lr"] == 5e-4
    assert runs["coord_ring/qmix/seed3"].config["train"]["lr"] == 7e-5
    assert runs["coord_ring/qmix/seed3"].config["env"]["layout"] == "coord_ring"
    assert runs["coord_ring/qmix/seed3"].config["train"]["seed"] == 3
    abl = S.plan(S.load(SWEEPS / "paper_smax_ablation.yaml", str(tmp_path / "a")), SWEEPS / "paper_smax_ablation.yaml")
    fixed = {(r.config["env"]["map"], r.config["env"]["fix_unit_types"], r.config["env"]["fix_start_positions"])
             for r in abl}
    assert len(fixed) == 8


def test_bad_sweep_files_fail_before_anything_runs(tmp_path):
    cases = [
        ({"algorithms": ["dec_adqn", "dqn"]}, "unknown algorithm 'dqn'"),
        ({"concurency": 2}, "unknown key concurency"),
        ({"environments": {"climb": {"config": "smoke/matrix_climb", "overrides": {"train.lr": -1}}}},
         r"run climb/dec_adqn/seed0: train\.lr: must be > 0"),
        ({"environments": {"climb": {"config": "no_such_preset"}}}, "unknown preset 'no_such_preset'"),
        ({"resources": {"num_gpus": -1}}, "num_gpus"),
        ({"seeds": [1, 1]}, "distinct"),
        ({"mode": "batch"}, "mode"),
    ]
    for body, message in cases:
        path = write(tmp_path, **body)
        with pytest.raises(C.ConfigError, match=message):
            S.plan(S.load(path, str(tmp_path / "out")), path)
    assert S.main([str(write(tmp_path, algorithms=["dqn"])), "--out", str(tmp_path / "o")]) == 2


def test_run_states_decide_what_a_rerun_does(tmp_path):
    path = write(tmp_path, overrides={"train.total_timesteps": 2000})
    sc = S.load(path, str(tmp_path / "out"))
    run = S.plan(sc, path)[0]
    assert run.key == "climb/dec_adqn/seed0" and run.path == tmp_path / "out" / "climb" / "dec_adqn" / "seed0"
    assert run.label == "t/climb/dec_adqn/seed0"
    assert S.existing_state(run) == "new"
    rd = RunDir(run.path)
    rd.write_config(C.from_dict(run.config))
    rd.log({"kind": "train", "env_steps": 64})
    assert S.existing_state(run) == "partial"
    rd.write_summary({"env_steps": 1024, "completed": False, "interrupted": True})
    assert S.existing_state(run) == "interrupted"  # stopped by a signal: carried on, not skipped
    rd.write_summary({"env_steps": 2048})
    assert S.existing_state(run) == "finished"
    # Where else the curves go changes nothing a run computes; nor does a config written
    # before the logging section existed.
    logged = write(tmp_path, overrides={"train.total_timesteps": 2000, "logging.tensorboard": True})
    assert S.existing_state(S.plan(S.load(logged, str(tmp_path / "out")), logged)[0]) == "finished"
    old = yaml.safe_load((run.path / "config.yaml").read_text())
    del old["logging"]
    (run.path / "config.yaml").write_text(yaml.safe_dump(old))
    assert S.existing_state(run) == "finished"
    # A config written before a key existed, run at what is now that key's default, is the
    # same run; the same key at another value is not.
    old["train"].pop("burn_in")
    (run.path / "config.yaml").write_text(yaml.safe_dump(old))
    assert S.existing_state(run) == "finished"
    old["train"]["lr"] = old["train"]["lr"] * 2
    (run.path / "config.yaml").write_text(yaml.safe_dump(old))
    assert S.existing_state(run) == "changed"
    rd.write_config(C.from_dict(run.config))
    # The same coordinates with another config is not the same run: it runs again.
    path2 = write(tmp_path, overrides={"train.total_timesteps": 4000})
    run2 = S.plan(S.load(path2, str(tmp_path / "out")), path2)[0]
    assert run2.path == run.path and S.existing_state(run2) == "changed"
    (run.path / "summary.json").unlink()
    (run.path / S.ERROR_FILE).write_text("Traceback ...")
    assert S.existing_state(run) == "failed"
    # --dry-run lists states and starts nothing.
    assert S.main([str(path), "--out", str(tmp_path / "out"), "--dry-run"]) == 0
    assert not (tmp_path / "out" / S.SUMMARY).exists()


def test_summary_table_lists_every_state():
    entries = [{"key": "a/vdn/seed0", "state": "finished", "skipped": True, "wall_s": 12.0, "env_steps": 3072,
                "final_test_return": 5.0, "final_test_win_rate": 0.0},
               {"key": "a/vdn/seed1", "state": "failed", "skipped": False, "wall_s": 3.0, "env_steps": None,
                "final_test_return": None, "final_test_win_rate": None}]
    table = S.format_table(entries)
    assert "finished (skipped)" in table and "failed" in table and "3072" in table


@pytest.mark.slow  # a training program or long wait: make test, not make check
def test_packed_seeds_train_as_one_task_and_read_as_separate_runs(tmp_path):
    path = write(tmp_path, seeds=[0, 1, 2, 4], pack_seeds=2,
                 overrides={"train.total_timesteps": 1024, "train.test_interval": 512, "train.log_interval": 512})
    sc = S.load(path, str(tmp_path / "out"))
    runs = S.plan(sc, path)
    todo = [(r, {}) for r in runs]
    tasks = [[r.key for r, _ in t] for t in S.pack(todo, sc.pack_seeds)]
    # Consecutive seeds of one environment and algorithm, at most two a task; seed 4 alone.
    assert tasks == [["climb/dec_adqn/seed0", "climb/dec_adqn/seed1"], ["climb/dec_adqn/seed2"],
                     ["climb/dec_adqn/seed4"], ["climb/vdn/seed0", "climb/vdn/seed1"], ["climb/vdn/seed2"],
                     ["climb/vdn/seed4"]]
    assert [len(t) for t in S.pack(todo, 0)] == [1] * len(runs)

    # The task of the first two runs, as a Ray worker runs it (without Ray).
    pair = runs[:2]
    job = {"keys": [r.key for r in pair], "paths": [str(r.path) for r in pair], "labels": [r.label for r in pair],
           "config": pair[0].config, "mode": "fused", "num_cpus": 1, "num_gpus": 0, "jax_threads": 0,
           "compile_cache": ""}
    results = S.execute(job)
    assert [r["state"] for r in results] == ["finished", "finished"], [r["error"] for r in results]
    assert [r["summary"]["num_seeds_vmapped"] for r in results] == [2, 2]
    # Each seed's summary is its own run's: its seed, and the final test of its own curves.
    for i, (result, run) in enumerate(zip(results, pair)):
        summary = result["summary"]
        assert (summary["seed_index"], summary["env_steps"]) == (i, 1024)
        assert yaml.safe_load(result["files"]["config.yaml"])["train"]["seed"] == run.seed == i
        tests = [row for row in map(json.loads, result["files"]["curves.jsonl"].splitlines()) if row["kind"] == "test"]
        assert [row["env_steps"] for row in tests] == [0, 512, 1024]
        assert summary["final_test_return"] == tests[-1]["test_return"] == json.loads(
            result["files"]["summary.json"])["final_test_return"]
    # Each seed's directory is that seed's run: a rerun of the sweep skips both.
    assert [S.existing_state(r) for r in pair] == ["finished", "finished"]
    assert S.existing_state(runs[2]) == "new"
    assert results[0]["files"]["curves.jsonl"] != results[1]["files"]["curves.jsonl"]


def test_pack_seeds_needs_a_fused_sweep(tmp_path):
    with pytest.raises(C.ConfigError, match="pack_seeds"):
        S.load(write(tmp_path, pack_seeds=2, mode="local"))
    assert S.main([str(write(tmp_path, mode="local")), "--pack-seeds", "4", "--dry-run"]) == 2


def test_a_task_sets_the_compile_cache_for_jax_without_importing_it(tmp_path):
    # A local or cluster run's task only starts `decadqn train`: JAX's import (seconds, a
    # few hundred MiB) would be for nothing. JAX reads the two variables when it is imported
    # (this process: tests/conftest.py set them before JAX was imported here).
    import os
    import subprocess
    import sys

    import jax

    assert jax.config.jax_compilation_cache_dir == os.environ["JAX_COMPILATION_CACHE_DIR"]
    code = ("import json, os, sys\n"
            "from services.launch.sweep import _prepare_process\n"
            f"_prepare_process(1, 0, 0, {str(tmp_path / 'cache')!r})\n"
            "print(json.dumps({'jax': 'jax' in sys.modules, 'dir': os.environ['JAX_COMPILATION_CACHE_DIR'],\n"
            "                  'secs': os.environ['JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS']}))\n")
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_")} | {"DECADQN_COMPILE_CACHE_MIN_SECS": "2"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=ROOT, timeout=120)
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout) == {"jax": False, "dir": str(tmp_path / "cache"), "secs": "2.0"}
