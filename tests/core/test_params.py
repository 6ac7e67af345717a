"""Parameter counts of the `paper` presets against the paper's Tables 2 and 3."""
import subprocess
import sys

import pytest

from decadqn_core import config as C
from decadqn_core import presets
from decadqn_core.envs import make_env
from decadqn_core.networks.param_table import count_params

LAYOUTS = ["cramped_room", "asymm_advantages", "coord_ring", "forced_coord", "counter_circuit"]


@pytest.mark.parametrize("layout", LAYOUTS)
def test_dec_adqn_overcooked_v2_mixer_is_3073_and_agent_about_2m(layout):
    counts = count_params(C.load(presets.resolve(layout)))
    assert counts["critic"]["mixer"] == 3073
    # Table 2: 1.9M (cramped_room) / 2.0M. jaxmarl 0.2.0 gives every layout the same 5x5x30
    # view, so every layout has the same agent here: 2,006,022.
    assert 1.85e6 <= counts["agent"]["total"] <= 2.05e6
    assert counts["agent"]["total"] == 2_006_022


@pytest.mark.parametrize("map_name", ["3m", "2s3z", "smacv2_10_units"])
def test_smax_agent_about_1_6m(map_name):
    counts = count_params(C.load(presets.resolve(map_name)))
    # Table 3: 1.6M on every map; the FC embedder grows with the observation (75..257 features).
    assert 1.55e6 <= counts["agent"]["total"] <= 1.75e6
    assert counts["agent"]["rnn"] == 1_574_912  # GRU 512 -> 512 (flax GRUCell)


@pytest.mark.parametrize("algo", ["iql", "vdn", "qmix", "qplex"])
def test_agent_network_is_identical_for_every_algorithm(algo):
    base = count_params(C.load(presets.resolve("cramped_room")))["agent"]
    other = count_params(C.load(presets.resolve("cramped_room"), [f"algo.name={algo}"]))
    assert other["agent"] == base
    assert bool(other["critic"]) == (algo in ("qmix", "qplex"))


def test_action_into_rnn_option_feeds_the_gru_and_keeps_3073():
    base = count_params(C.load(presets.resolve("cramped_room")))["critic"]
    counts = count_params(C.load(presets.resolve("cramped_room"), ["network.action_into_rnn=true"]))["critic"]
    # The GRU is as wide as its input (1024 observation + 1024 action features), so the mixer
    # reads [GRU 2048, state 1024]: still 3073, now with the action inside the recurrence.
    assert counts["mixer"] == 3073
    w, x = 2048, 2048
    assert counts["rnn"] == 3 * x * w + 3 * w * w + 4 * w
    assert counts["rnn"] > base["rnn"]


# Table 3 of the paper, in millions: (Dec-ADQN mixer, QPLEX mixer), and what we count. The
# Dec-ADQN mixer is the authors' SMAX variant: Dense(64(N+1)) -> Dense(64(N+1)) -> Dense(1)
# over [GRU (N*hidden + 256), state embedding 256]; QPLEX is dmaq_general with 10 kernels of
# 3-layer extractors (64 wide) and 64-wide weight/bias hypernetworks.
TABLE3 = {
    "3s_vs_5z": (0.6, 0.3, 590_593, 347_596),
    "2s3z": (1.3, 0.4, 1_328_257, 412_408),
    "3s5z_vs_3s6z": (3.0, 0.6, 2_987_713, 628_410),
    "3s5z": (3.0, 0.6, 2_987_713, 598_714),
    "6h_vs_8z": (1.8, 0.5, 1_807_681, 530_062),
    "smacv2_5_units": (1.3, 0.4, 1_328_257, 412_408),
    "smacv2_10_units": (4.4, 0.7, 4_462_657, 729_318),
    # The marine maps' QPLEX rows only: their 0.1M Dec-ADQN mixers fit no width rule that
    # gives the other seven rows (docs/algorithms.md).
    "5m_vs_6m": (None, 0.4, 1_328_257, 440_184),
    "10m_vs_11m": (None, 0.8, 4_462_657, 760_294),
}


@pytest.mark.parametrize("map_name", sorted(TABLE3))
def test_table3_dec_adqn_mixer(map_name):
    paper, _, ours, _ = TABLE3[map_name]
    counts = count_params(C.load(presets.resolve(map_name)))
    assert counts["critic"]["mixer"] == ours
    if paper is not None:
        # Table 3 prints 4.4M for smacv2_10_units, where this architecture gives 4.46M.
        assert abs(ours / 1e6 - paper) < 0.07, (ours, paper)


@pytest.mark.parametrize("map_name", sorted(TABLE3))
def test_table3_qplex_mixer(map_name):
    _, paper, _, ours = TABLE3[map_name]
    counts = count_params(C.load(presets.resolve(map_name), ["algo.name=qplex"]))
    assert counts["critic"]["total"] == ours
    assert round(ours / 1e6, 1) == paper


@pytest.mark.parametrize("map_name", ["3m", "2s3z", "smacv2_10_units"])
def test_smax_agent_sees_its_one_hot_id(map_name):
    cfg = C.load(presets.resolve(map_name))
    counts = count_params(cfg)
    spec = make_env(cfg.env).spec
    d = spec.obs_shape[0] + spec.num_agents
    assert counts["agent"]["obs_embedder"] == d * 512 + 512


# `decadqn params --env cramped_room --json` as a subprocess, one JSON document with the
# critic's 3073 parameters: tests/test_json_output.py (the installed script; the document
# equals count_params, whose 3073 is test_dec_adqn_overcooked_v2_mixer_is_3073 above).


@pytest.mark.subprocess
def test_params_cli_rejects_unknown_preset_with_choices_before_importing_jax():
    # -X importtime lists every module the command imported, on stderr.
    out = subprocess.run([sys.executable, "-X", "importtime", "-m", "services.cli", "params", "--env", "kitchen"],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 2
    assert "unknown preset 'kitchen'" in out.stderr and "cramped_room" in out.stderr
    imported = {line.split("|")[-1].strip() for line in out.stderr.splitlines() if line.startswith("import time:")}
    assert "decadqn_core.config" in imported
    assert not {m for m in imported if m.split(".")[0] in ("jax", "jaxlib", "flax", "jaxmarl")}


@pytest.mark.parametrize("algo, shared", [("dec_adqn", True), ("qmix", False)])
def test_the_counts_a_run_writes_from_its_parameters_equal_count_params(algo, shared):
    import jax

    from decadqn_core.envs import make_env
    from decadqn_core.networks.param_table import counts_of
    from decadqn_core.update import build

    cfg = C.load(presets.resolve("smoke/smax_3m"),
                 [f"algo.name={algo}", f"network.share_agent_params={str(shared).lower()}",
                  f"network.agent_id={str(shared).lower()}", "network.hidden=8"])
    spec = make_env(cfg.env).spec
    params = build(cfg, spec).init(jax.random.PRNGKey(0)).params
    assert counts_of(params, cfg, spec.name, spec.num_agents) == count_params(cfg)
