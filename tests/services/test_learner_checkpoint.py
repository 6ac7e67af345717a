"""Learner checkpoints hold the whole state (parameters, targets, optimizer, counters, RNG,
config), are written atomically, and a restored learner continues exactly where the saved
one would have."""
from __future__ import annotations

import hashlib

from flax import serialization
import jax
import numpy as np
import pytest
from svc_helpers import REPO
import yaml

from decadqn_core import config as C
from decadqn_core import presets
from decadqn_core.update import critic_hidden_size
from decadqn_files.fence import Fence, FencedError
from services.roles import checkpoint as ckpt
from services.roles.learner import LearnerCore
from services.roles.specs import table_spec

# A safety net, not a speed check: compiling the learner takes ~1 min on an idle 2-core
# machine and several times that on a loaded one (the module fixture's time counts here).
pytestmark = pytest.mark.timeout(1800)


def climb_cfg(*overrides):
    return C.load(presets.resolve(str(REPO / "configs/smoke/matrix_climb.yaml")),
                  ["train.lr_linear_decay=true", *overrides])


def batches(core: LearnerCore, seed: int) -> list[dict]:
    cfg = core.cfg
    spec = table_spec(cfg, core.env_spec, critic_hidden_size(core.learner))
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(cfg.train.num_epochs):
        b = {}
        for f in spec.fields:
            shape = (cfg.train.batch_size, *f.shape)
            if f.name == "action":
                b[f.name] = rng.integers(0, int(f.high), shape).astype(f.np_dtype)
            elif f.dtype == "bool":
                b[f.name] = np.ones(shape, bool) if f.name in ("avail", "valid") else rng.random(shape) < 0.3
            elif f.name == "param_version":
                b[f.name] = np.zeros(shape, f.np_dtype)
            else:
                b[f.name] = rng.standard_normal(shape).astype(f.np_dtype)
        out.append(b)
    return out


def states_equal(a, b) -> bool:
    return all(np.array_equal(np.asarray(x), np.asarray(y))
               for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)))


@pytest.fixture(scope="module")
def trained():
    core = LearnerCore(climb_cfg())
    for seed in range(3):
        core.step(batches(core, seed))
    return core


def test_restore_continues_exactly(trained, tmp_path):
    core = trained
    path = core.save(tmp_path)
    assert path.name == f"ckpt-{core.grad_steps:010d}.msgpack"
    fresh = LearnerCore(core.cfg)
    assert not states_equal(fresh.state.params, core.state.params)
    assert fresh.restore(tmp_path) == path
    assert states_equal(fresh.state, core.state)  # params, targets, optimizer state, grad_steps
    assert np.array_equal(np.asarray(fresh.key), np.asarray(core.key))
    for k in ("grad_steps", "sequences", "staleness_sum", "staleness_max"):
        assert fresh.counters[k] == core.counters[k]
    assert fresh.counters["restores"] == 1
    # One more group from both: identical (learning-rate schedule and RNG carried over).
    nxt = batches(core, 99)
    core.step(nxt)
    fresh.step(nxt)
    assert states_equal(fresh.state, core.state) and fresh.grad_steps == core.grad_steps


def test_checkpoint_holds_the_config_and_no_temporary_files(trained, tmp_path):
    path = trained.save(tmp_path)
    payload = serialization.msgpack_restore(path.read_bytes())
    assert payload["format"] == ckpt.FORMAT and payload["version"] == 3
    body = serialization.msgpack_restore(payload["body"])
    assert yaml.safe_load(body["config"])["train"]["lr"] == trained.cfg.train.lr
    assert [p.name for p in tmp_path.iterdir()] == [path.name]


def test_keeps_the_newest_and_sets_a_torn_file_aside(tmp_path):
    core = LearnerCore(climb_cfg())
    saved = []
    for seed in range(3):
        core.step(batches(core, seed))
        saved.append(core.save(tmp_path, keep=2))
    assert ckpt.list_checkpoints(tmp_path) == saved[1:]
    saved[2].write_bytes(saved[2].read_bytes()[:100])  # as if cut off mid-write by another tool
    fresh = LearnerCore(core.cfg)
    assert fresh.restore(tmp_path) == saved[1]
    assert fresh.grad_steps == 2 * core.cfg.train.num_epochs
    assert (tmp_path / (saved[2].name + ".corrupt")).exists()


def test_checkpoint_of_other_networks_is_refused_and_kept(trained, tmp_path):
    path = trained.save(tmp_path)
    other = LearnerCore(climb_cfg("network.hidden=8"))
    with pytest.raises(ckpt.CheckpointMismatch, match="ckpt-"):
        other.restore(tmp_path)
    assert path.exists()


def test_a_flipped_bit_fails_the_checksum_and_the_file_is_set_aside(trained, tmp_path):
    """Before the checksum, a bit flipped inside a parameter array restored silently."""
    older = trained.save(tmp_path / "a")
    data = bytearray(older.read_bytes())
    data[len(data) // 2] ^= 0x10  # inside the parameters
    newer = older.with_name("ckpt-9999999999.msgpack")
    newer.write_bytes(bytes(data))
    with pytest.raises(ckpt.CheckpointError, match="checksum"):
        ckpt.load(newer, jax.device_get(trained.state))
    fresh = LearnerCore(trained.cfg)
    assert fresh.restore(tmp_path / "a") == older
    assert (newer.parent / (newer.name + ".corrupt")).exists()


@pytest.mark.parametrize("version", [1, 2])
def test_a_damaged_version_number_is_corruption_and_the_older_checkpoint_restores(trained, tmp_path, version):
    """The checksum covered only the body: version 2 -> 1 read as a v1 file whose missing
    keys raised CheckpointMismatch, never set aside, and the learner refused to start
    although an older valid checkpoint was there. Now the header is inside the checksum."""
    older = trained.save(tmp_path)
    payload = serialization.msgpack_restore(older.read_bytes())
    payload["version"] = version
    newer = older.with_name("ckpt-9999999999.msgpack")
    newer.write_bytes(serialization.msgpack_serialize(payload))
    with pytest.raises(ckpt.CheckpointError) as err:
        ckpt.load(newer, jax.device_get(trained.state))
    assert not isinstance(err.value, ckpt.CheckpointMismatch)
    fresh = LearnerCore(trained.cfg)
    assert fresh.restore(tmp_path) == older and fresh.grad_steps == trained.grad_steps
    assert (newer.parent / (newer.name + ".corrupt")).exists()


def test_v2_and_v1_files_written_before_still_load(trained, tmp_path):
    path = trained.save(tmp_path)
    payload = serialization.msgpack_restore(path.read_bytes())
    v2 = {**payload, "version": 2, "sha256": hashlib.sha256(payload["body"]).hexdigest()}
    v1 = {"format": ckpt.FORMAT, "version": 1, **serialization.msgpack_restore(payload["body"])}
    template = jax.device_get(trained.state)
    for old in (v2, v1):
        path.write_bytes(serialization.msgpack_serialize(old))
        state, _key, counters, _cfg = ckpt.load(path, template)
        assert states_equal(state, trained.state) and counters["grad_steps"] == trained.grad_steps


def test_a_checkpoint_that_cannot_be_read_fails_the_restore_and_stays(trained, tmp_path):
    """Before: a read error (permission, I/O) set the file aside and the learner started
    from step 0. A directory in the checkpoint's place reads with an OSError even as root."""
    good = trained.save(tmp_path)
    unreadable = good.with_name("ckpt-9999999999.msgpack")
    unreadable.mkdir()
    fresh = LearnerCore(trained.cfg)
    with pytest.raises(ckpt.CheckpointUnreadable, match="cannot be read"):
        fresh.restore(tmp_path)
    assert unreadable.is_dir() and good.exists() and not list(tmp_path.glob("*.corrupt"))


def test_only_corrupt_checkpoints_refuse_a_start_from_step_0(trained, tmp_path):
    path = trained.save(tmp_path)
    path.write_bytes(b"garbage")
    with pytest.raises(ckpt.CheckpointError, match="all 1 learner checkpoints are corrupt"):
        LearnerCore(trained.cfg).restore(tmp_path)


def test_a_learner_that_outlived_a_partition_can_neither_checkpoint_nor_prune_its_replacements(trained, tmp_path):
    """The learner's host was declared lost behind a partition and its replacement started
    elsewhere from the same (shared) checkpoint directory, while the old learner trained on
    beside it. Unfenced, the old one's next checkpoint (more gradient steps, so the newest
    by name) pruned the replacement's and a later restart restored the old one's state."""
    old = Fence(tmp_path, "learner")
    old.take()
    first = trained.save(tmp_path, keep=1, fence=old)
    new = Fence(tmp_path, "learner")
    assert new.take() == old.epoch + 1
    replacement = LearnerCore(trained.cfg)
    assert replacement.restore(tmp_path) == first
    trained.step(batches(trained, 7))  # the old learner goes on behind the partition
    with pytest.raises(FencedError, match=f"newer learner took epoch {new.epoch}"):
        trained.save(tmp_path, keep=1, fence=old)
    assert ckpt.list_checkpoints(tmp_path) == [first]
    replacement.step(batches(replacement, 8))
    mine = replacement.save(tmp_path, keep=1, fence=new)
    assert ckpt.list_checkpoints(tmp_path) == [mine] and not list(tmp_path.glob(".*.tmp-*"))
    with pytest.raises(FencedError):
        trained.save(tmp_path, keep=1, fence=old)
    assert ckpt.list_checkpoints(tmp_path) == [mine]
    assert LearnerCore(trained.cfg).restore(tmp_path) == mine
