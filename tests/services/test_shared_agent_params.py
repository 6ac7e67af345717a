"""With shared agent parameters (the paper presets), the learner publishes the one agent
network and the actors act with exactly that set: over a real ParameterService on 127.0.0.1,
through the learner's and the actor's own publish / fetch code."""
from __future__ import annotations

import jax
import numpy as np
import pytest

from decadqn_core import config as C
from decadqn_core.presets import CONFIG_DIR
from services.params.server import ParameterServer
from services.roles.actor import ActorLoop
from services.roles.learner import LearnerCore, LearnerLoop

pytestmark = pytest.mark.timeout(900)

SMALL = ["network.hidden=8", "train.num_envs=2", "train.num_steps=12", "train.batch_size=2",
         "train.buffer_size=16", "train.learning_starts=0", "train.test_interval=0", "env.max_steps=10"]


@pytest.mark.slow  # a training program or long wait: make test, not make check
def test_learner_and_actors_hold_one_agent_parameter_set(tmp_path):
    cfg = C.load(CONFIG_DIR / "smoke" / "smax_3m.yaml", SMALL)
    assert cfg.network.share_agent_params and cfg.network.agent_id
    learner = LearnerLoop(cfg, replay_resolve=lambda: "127.0.0.1:1", token="tok", host="127.0.0.1", port=0,
                          checkpoint_dir=str(tmp_path))
    learner.core = LearnerCore(cfg)
    learner.server = ParameterServer("127.0.0.1", 0, token="tok")
    learner.server.start()
    try:
        learner._publish()
        actor = ActorLoop(cfg, 0, replay_resolve=lambda: "127.0.0.1:1",
                          params_resolve=lambda: f"127.0.0.1:{learner.server.port}", token="tok")
        answer = actor._wait_for_params()
        actor.params.close()
    finally:
        learner.server.stop()
    assert answer.shared and answer.num_agents == 3
    held = learner.core.state.params["agent"]
    got = answer.params
    # The same tree, bit for bit, with no agent axis: one network, nothing else.
    assert jax.tree_util.tree_structure(got) == jax.tree_util.tree_structure(held)
    for a, b in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(held)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    kernel = got["params"]["obs_embedder"]["dense"]["kernel"]
    spec = learner.core.env_spec
    assert kernel.shape == (spec.obs_shape[0] + spec.num_agents, 8)  # observation + one-hot id
    assert got["params"]["q_head"]["kernel"].shape == (8, spec.num_actions)
    # The actor runs these parameters: its rollout takes them as they came. The agents' recurrent
    # state it ends with is what the learner's agent network computes with the learner's own
    # parameters over the observations the rollout recorded, and its sequences carry the version.
    act, carry, tail, key = actor._build()
    carry, _, seqs, _, _ = act(jax.device_put(got), carry, tail, 0, key, answer.version)
    seqs = jax.device_get(seqs)
    assert seqs["action"].shape == (2, 12, 3)
    assert (seqs["param_version"] == answer.version).all()
    h_end, _ = learner.core.learner.model.agent.apply(held, seqs["h0_agents"], np.swapaxes(seqs["obs"], 0, 1),
                                                      np.swapaxes(seqs["first"], 0, 1))
    np.testing.assert_allclose(np.asarray(carry.h), np.asarray(h_end), rtol=1e-5, atol=1e-6)
