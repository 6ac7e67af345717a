"""Fed the same batches, the distributed learner's state after N updates equals the fused
trainer's bit for bit: parameters, target networks, optimizer state, step counter. The
batches travel through a real replay server (gRPC on 127.0.0.1) on the way, so the wire
path is shown to preserve every byte as well."""
from __future__ import annotations

import jax
import numpy as np
import pytest
from svc_helpers import REPO, smoke_cfg

from decadqn_core import config as C
from decadqn_core import presets
from decadqn_core import sequences as S
from decadqn_core.fused import FusedTrainer
from services.replay.client import ReplayClient
from services.replay.server import ReplayServer, ServerConfig, TableConfig
from services.roles.learner import LearnerCore
from services.roles.specs import table_spec

# A safety net, not a speed check: the compiles take minutes on a shared 2-core machine and
# several times that on a loaded one.
pytestmark = [pytest.mark.slow, pytest.mark.timeout(2400)]


def through_replay(client: ReplayClient, batch: dict) -> dict:
    """Insert B sequences into a table of capacity B and sample B: all of them, reordered
    by key into insertion order."""
    client.insert(batch)
    got = client.sample_batch(len(batch["valid"]), with_keys=True)
    order = np.argsort(got.pop("_key"))
    return {k: v[order] for k, v in got.items()}


def leaves_equal(a, b) -> list[str]:
    bad = []
    for (path, x), y in zip(jax.tree_util.tree_leaves_with_path(a), jax.tree_util.tree_leaves(b)):
        if not np.array_equal(np.asarray(x), np.asarray(y)):
            bad.append(jax.tree_util.keystr(path))
    return bad


@pytest.mark.parametrize("config,overrides", [
    # OvercookedV2 smoke preset (on CPU: host-driven updates); learning from the second
    # rollout, targets synced every 4 steps.
    (None, ("train.learning_starts=256", "train.target_update_interval=2")),
    # SMAX (no convolutions: one jitted scan per chunk in the fused trainer, one per update
    # group in the learner, on every backend); Dec-ADQN with the authors' SMAX U.
    ("configs/smoke/smax_3m.yaml", ("train.learning_starts=256", "train.target_update_interval=1",
                                    "train.num_envs=4", "train.batch_size=4", "train.num_steps=32")),
])
def test_learner_state_equals_fused_after_n_updates(config, overrides):
    cfg = smoke_cfg(*overrides) if config is None else C.load(presets.resolve(str(REPO / config)), list(overrides))
    t = cfg.train
    fused = FusedTrainer(cfg)
    core = LearnerCore(cfg)
    assert fused.scans() == core.scan_group == (config is not None or jax.default_backend() != "cpu")
    state = fused.init()
    assert not leaves_equal(state.train, core.state), "both modes must start from the same parameters"

    spec = table_spec(cfg, fused.spec, fused.critic_hidden)
    server = ReplayServer(ServerConfig(tables=[TableConfig(max_size=t.batch_size, spec=spec)]))
    server.start()
    collect = jax.jit(fused._collect)  # no donation: `state` is used again by the chunk below
    chunk = fused.make_chunk(1)
    updates = 0
    try:
        with ReplayClient(f"127.0.0.1:{server.port}", timeout=120) as client:  # generous: calls return when done
            for _ in range(6):
                learns = fused.learns_after(int(state.iteration))
                after_collect, _, k_learn = collect(state)
                batches = []
                if learns:
                    # The batches the fused trainer's learn steps draw from its buffer.
                    for k in jax.random.split(k_learn, t.num_epochs):
                        k_sample = jax.random.split(k)[0]
                        batch = jax.device_get(S.buffer_sample(after_collect.buffer, k_sample, t.batch_size))
                        sent = {name: np.asarray(v) for name, v in batch.items()}
                        got = through_replay(client, sent)
                        for name in sent:
                            assert got[name].dtype == sent[name].dtype
                            np.testing.assert_array_equal(got[name], sent[name])
                        batches.append(jax.device_put(got))
                state, _ = chunk(state)
                if batches:
                    core.step(batches)
                    updates += len(batches)
    finally:
        server.stop()
    assert updates >= 8 and int(state.train.grad_steps) == updates == core.grad_steps
    assert updates // (t.target_update_interval * t.num_epochs) >= 2, "target syncs must be exercised"
    assert not leaves_equal(state.train.params, core.state.params)
    assert not leaves_equal(state.train.target, core.state.target)
    assert not leaves_equal(state.train.opt_state, core.state.opt_state)
    # The parameters moved: equality is not the trivial one of two untouched states.
    assert leaves_equal(fused.init().train.params, core.state.params)
