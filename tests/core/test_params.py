"""Parameter counts of the `paper` presets against the paper's Tables 2 and 3."""
import json
import subprocess
import sys

import pytest

from decadqn_core import config as C
from decadqn_core import presets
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


def test_action_into_rnn_option_changes_the_mixer():
    counts = count_params(C.load(presets.resolve("cramped_room"), ["network.action_into_rnn=true"]))
    assert counts["critic"]["mixer"] == 2 * 1024 + 1


def test_params_cli_json():
    out = subprocess.run([sys.executable, "-m", "services.cli", "params", "--env", "cramped_room", "--json"],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    data = json.loads(out.stdout)  # the whole of stdout: one JSON document
    assert data["critic"]["mixer"] == 3073


def test_params_cli_rejects_unknown_preset_with_choices():
    out = subprocess.run([sys.executable, "-m", "services.cli", "params", "--env", "kitchen"],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 2
    assert "unknown preset 'kitchen'" in out.stderr and "cramped_room" in out.stderr
