"""Config loading: every preset parses; every malformed value names its key."""
import subprocess
import sys

import pytest
import yaml

from decadqn_core import config as C
from decadqn_core.presets import CONFIG_DIR

PRESETS = sorted(p for p in CONFIG_DIR.rglob("*.yaml") if "sweeps" not in p.parts)


def _leaves(tree: dict, prefix: str = ""):
    for key, value in tree.items():
        if isinstance(value, dict) and value:
            yield from _leaves(value, f"{prefix}{key}.")
        else:
            yield f"{prefix}{key}", value


def _plain(value):
    """A config value as YAML spells it: tuples as lists; numbers YAML 1.1 reads as strings
    ("5.0e6") as the numbers the loader takes them for."""
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, str):
        try:
            return float(value)
        except ValueError:
            return value
    return value


def _merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for key, value in over.items():
        out[key] = _merge(out[key], value) if isinstance(value, dict) and isinstance(out.get(key), dict) else value
    return out


def _preset(path) -> dict:
    """What a preset file says, read here without the loader: its `base:` first, the file over it."""
    data = yaml.safe_load(path.read_text()) or {}
    base = data.pop("base", None)
    return _merge(_preset(path.parent / base), data) if base else data


@pytest.mark.parametrize("path", PRESETS, ids=lambda p: str(p.relative_to(CONFIG_DIR)))
def test_every_preset_loads(path):
    cfg = C.load(path)
    # Every value the preset sets (its `base:` chain and its algorithm's per_algo block
    # included) is the one the config holds; the rest are the defaults.
    data = _preset(path)
    per_algo = data.pop("per_algo", None) or {}
    data = _merge(data, per_algo.get(cfg.algo.name, {}))
    loaded = dict(_leaves(C.to_dict(cfg)))
    given = dict(_leaves(data))
    assert given, f"{path} sets nothing"
    wrong = {key: (value, loaded.get(key, "<missing>")) for key, value in given.items()
             if _plain(loaded.get(key, "<missing>")) != _plain(value)}
    assert not wrong, f"{path}: preset value != loaded value: {wrong}"


def test_paper_presets_carry_table_1():
    ov = C.load(CONFIG_DIR / "paper" / "overcooked_v2_coord_ring.yaml")
    assert (ov.train.total_timesteps, ov.train.num_envs, ov.train.num_steps) == (5_000_000, 16, 32)
    assert (ov.train.buffer_size, ov.train.batch_size, ov.network.hidden) == (10_000, 128, 512)
    assert (ov.train.max_grad_norm, ov.train.num_epochs, ov.train.lr_linear_decay) == (1.0, 4, True)
    assert ov.train.lr == 5e-4  # Dec-ADQN's OvercookedV2 rate (Appendix E)
    assert C.load(CONFIG_DIR / "paper" / "overcooked_v2_coord_ring.yaml", ["algo.name=qmix"]).train.lr == 7e-5
    sm = C.load(CONFIG_DIR / "paper" / "smax_2s3z.yaml")
    assert (sm.train.total_timesteps, sm.train.num_steps, sm.train.buffer_size, sm.train.batch_size) == (
        10_000_000, 128, 5000, 32)
    assert (sm.train.lr, sm.train.max_grad_norm, sm.train.num_epochs, sm.env.reward_scale) == (5e-5, 10.0, 8, 10.0)
    assert sm.train.learning_starts == 10_000 and not sm.train.lr_linear_decay


@pytest.mark.parametrize("override,message", [
    (["train.lr=fast"], "train.lr: expected a number"),
    (["train.num_envs=2.5"], "train.num_envs: expected an integer"),
    (["train.nonsense=1"], "unknown key train.nonsense"),
    (["envv.name=smax"], "unknown key envv"),
    (["env.layout=kitchen"], "env.layout: unknown layout 'kitchen'; valid choices: ['cramped_room'"),
    (["env.name=smax", "env.map=4m"], "env.map: unknown map '4m'; valid choices: ["),
    (["algo.name=maddpg"], "algo.name: unknown algorithm 'maddpg'; valid choices: ['dec_adqn', 'iql'"),
    (["algo.greedy_from=both"], "algo.greedy_from: 'both' is not one of ['online', 'target']"),
    (["network.action_into_rnn=maybe"], "network.action_into_rnn: expected true/false"),
    (["train.burn_in=40"], "train.burn_in: must be in [0, num_steps)"),
    (["train.gamma=1.5"], "train.gamma: must be in (0, 1]"),
    (["train.buffer_size=8"], "train.buffer_size: 8 sequences cannot fill a batch"),
    (["env.name=smax", "env.map=3m", "env.fix_unit_types=true"], "env.fix_unit_types"),
])
def test_bad_values_name_the_key(override, message):
    with pytest.raises(C.ConfigError) as err:
        C.load(CONFIG_DIR / "smoke" / "overcooked_v2_cramped_room.yaml", override)
    assert message in str(err.value)


def test_bad_yaml_and_missing_file(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("train: [1, 2\n")
    with pytest.raises(C.ConfigError, match="not valid YAML"):
        C.load(bad)
    with pytest.raises(C.ConfigError, match="does not exist"):
        C.load(tmp_path / "nope.yaml")
    top = tmp_path / "list.yaml"
    top.write_text("- 1\n")
    with pytest.raises(C.ConfigError, match="mapping"):
        C.load(top)


def test_per_algo_block_is_checked_and_command_line_wins(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text("per_algo:\n  dqn:\n    train: {lr: 1.0}\n")
    with pytest.raises(C.ConfigError, match="per_algo.dqn: unknown algorithm"):
        C.load(f)
    cfg = C.load(CONFIG_DIR / "paper" / "overcooked_v2_cramped_room.yaml", ["train.lr=0.01"])
    assert cfg.train.lr == 0.01


@pytest.mark.subprocess  # `python -m services.cli train` (it exits before importing JAX)
@pytest.mark.parametrize("args,message", [
    (["--set", "env.layout=kitchen"], "valid choices: ['cramped_room'"),
    (["--set", "algo.name=coma"], "valid choices: ['dec_adqn'"),
    (["--set", "env.name=smax", "--set", "env.map=99z"], "env.map: unknown map '99z'"),
    (["--mode", "remote"], "--mode: unknown mode 'remote'"),
])
def test_train_fails_fast_before_compiling(args, message):
    # -X importtime: every module the process imported, one stderr line each.
    out = subprocess.run([sys.executable, "-X", "importtime", "-m", "services.cli", "train", "--config",
                          "smoke/overcooked_v2_cramped_room", *args],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 2
    assert message in out.stderr
    assert "run directory" not in out.stdout  # nothing was started
    # Fast because the error comes before JAX is imported (nothing can compile without it).
    imported = {line.rsplit("|", 1)[1].strip() for line in out.stderr.splitlines() if line.startswith("import time:")}
    assert "decadqn_core.config" in imported and "jax" not in imported, sorted(m for m in imported if "jax" in m)
