"""train.num_seeds: S seeds vmapped in one fused program give the curves, tests and run files
of S separate runs of seeds seed, seed+1, ... (within float tolerance), on both of the fused
trainer's loops."""
import json

import numpy as np
import pytest
import yaml

from decadqn_core import config as C
from decadqn_core.presets import CONFIG_DIR
from services.launch.fused_run import train_into

SEEDS = 2
NUMERIC = ("train_return", "loss", "loss_u", "q_mean", "target_mean", "grad_norm", "eps", "episodes")


def climb(*extra):
    return C.load(CONFIG_DIR / "smoke" / "matrix_climb.yaml",
                  ["train.total_timesteps=2048", "train.test_interval=1024", "train.log_interval=512",
                   "train.seed=5", "run.progress_bar=false", *extra])


def curves(path):
    return [json.loads(line) for line in (path / "curves.jsonl").read_text().splitlines()]


def assert_rows_close(got, want, where):
    assert [r["kind"] for r in got] == [r["kind"] for r in want], where
    for g, w in zip(got, want):
        assert (g["env_steps"], g["grad_steps"]) == (w["env_steps"], w["grad_steps"]), where
        for k in (*NUMERIC, "test_return", "test_return_std", "residual", "loss_q"):
            if k in w:
                np.testing.assert_allclose(g[k], w[k], rtol=2e-4, atol=2e-5,
                                           err_msg=f"{where}: {k} at {w['env_steps']}")


@pytest.mark.parametrize("loop", ["scan", "host"])
@pytest.mark.slow  # a training program or long wait: make test, not make check
def test_vmapped_seeds_give_the_curves_of_separate_runs(tmp_path, loop):
    cfg = climb(f"train.loop={loop}", f"train.num_seeds={SEEDS}")
    paths = [tmp_path / f"packed-{i}" for i in range(SEEDS)]
    packed = train_into(cfg, paths)
    assert len(packed) == SEEDS and all(s["num_seeds_vmapped"] == SEEDS for s in packed)

    for i in range(SEEDS):
        alone = climb(f"train.loop={loop}", f"train.seed={5 + i}")
        want = train_into(alone, tmp_path / f"alone-{i}")
        # The seed's run directory reads as the run of that seed alone.
        cfg_i = yaml.safe_load((paths[i] / "config.yaml").read_text())
        assert cfg_i["train"]["seed"] == 5 + i and cfg_i["train"]["num_seeds"] == 1
        assert (paths[i] / "provenance.json").exists()
        assert_rows_close(curves(paths[i]), curves(tmp_path / f"alone-{i}"), f"seed {5 + i}")
        got = json.loads((paths[i] / "summary.json").read_text())
        for k in ("env_steps", "grad_steps"):
            assert got[k] == want[k]
        for k in ("final_test_return", "random_test_return"):
            np.testing.assert_allclose(got[k], want[k], rtol=1e-5, err_msg=k)

    # The seeds are not one run copied: their curves differ.
    losses = [[r["loss"] for r in curves(p) if "loss" in r] for p in paths]
    assert losses[0] != losses[1]


def test_num_seeds_is_validated_and_distributed_modes_refuse_it(capsys):
    with pytest.raises(C.ConfigError, match="train.num_seeds"):
        climb("train.num_seeds=0")
    from services.cli import main

    rc = main(["train", "--mode", "local", "--config", str(CONFIG_DIR / "smoke" / "matrix_climb.yaml"),
               "--set", "train.num_seeds=2"])
    assert rc == 2 and "train.num_seeds" in capsys.readouterr().err
