"""The actor role: E vectorised environments acting with the agents' Q_i only.

Each loop turn is one jitted call that rolls K steps (the core's `make_rollout`) and cuts
the records into E sequences of the contract (`sequences.cut`: stored initial recurrent
states, burn-in overlap with the previous rollout); the host streams them to replay as
one insert request, which replay stores whole or not at all, so an actor that dies mid-
rollout leaves no partial sequence behind. Parameters come from the learner's
ParameterService through a VariableClient every `param_sync` env steps, fetched in the
background while the next rollouts run. ε and the shaping weight follow the global env
step: the run's rollouts are claimed from a shared budget (the registry), and the count
claimed before a rollout is the step it starts at (every sequence holds num_steps steps).
"""
from __future__ import annotations

import collections
import os
import threading
import time

import grpc
import jax
import numpy as np

from decadqn_core import config as C
from decadqn_core import sequences as S
from decadqn_core.acting import epsilon
from decadqn_core.envs import make_env
from decadqn_core.rollout import episode_summary, init_carry_program, make_rollout
from decadqn_core.update import build, critic_hidden_size
from services import run_config as RC
from services.params.client import VariableClient
from services.replay.client import ReplayClient
from services.roles.compile_once import first_call
from services.roles.role_base import Worker, role_logger
from services.roles.specs import table_spec
from services.rpc import grpc_common
from services.rpc.addresses import HELD, STALE

# Rate-limiter waits are part of normal operation (the learner sets the pace), so an insert
# may wait this long before the actor treats the replay service as stuck.
_INSERT_WAIT_S = 3600.0


class ActorLoop(Worker):
    def __init__(self, cfg: C.Config, index: int, *, replay_resolve, params_resolve, token: str | None,
                 incarnation: int = 1, run_dir: str | None = None, claim=None, give_back=None,
                 writer_prefix: str = "", metrics=None):
        self.log = role_logger(run_dir, f"actor{index}")
        super().__init__(f"actor{index}", self.log)
        self.cfg, self.sc, self.index = cfg, RC.parse(cfg), index
        self.incarnation = incarnation
        # claim(n) -> sequences claimed before, None when the run's total is spent, or HELD
        # while the run is held; reserves n sequences (None instead of a function: no budget,
        # run until stopped).
        self._claim = claim
        # give_back(stored) -> sequences returned to the budget: what this role claimed in
        # the run and replay does not hold from its writers (ids starting writer_prefix) died
        # with an earlier incarnation (its process or host lost), and is run again.
        self._give_back, self.writer_prefix = give_back, writer_prefix
        self._replay_resolve, self._token = replay_resolve, token
        self.params = VariableClient(params_resolve, token=token, timeout=self.sc.connect_timeout_s,
                                     **RC.client_tls(self.sc))
        self._stats: collections.deque = collections.deque(maxlen=100_000)
        self._stats_lock = threading.Lock()
        self.rollouts = 0
        self._watchdog = None  # the stall watchdog of main(); decadqn_core/watchdog.py
        self.env_steps = 0  # this incarnation's
        self.inserted = 0
        self.lost = 0  # sequences sent that no replay acknowledged before this actor gave up on them
        self.global_inserts = 0
        self.param_version = -1
        self.state = "starting"
        self._client = self._writer = None
        self._last_writer: dict = {}
        self._handover = None  # a failed writer's numbering and unsent/undurable requests, for the next
        self.metrics = metrics  # services.metrics.ServedMetrics of this actor, or None

    # -- setup ---------------------------------------------------------------------
    def _build(self):
        cfg, t = self.cfg, self.cfg.train
        env = make_env(cfg.env)
        learner = build(cfg, env.spec)  # only the agent network and U's state size are used
        agent = learner.model.agent
        critic_hidden = critic_hidden_size(learner)
        rollout = make_rollout(env, agent, cfg, t.num_steps)

        def act(agent_params, carry, tail, env_step, key, version):
            eps = epsilon(cfg, env_step)
            carry, records, stats = rollout(agent_params, carry, env_step, eps, key)
            seqs, tail = S.cut(tail, records, critic_hidden, version)
            return carry, tail, seqs, episode_summary(stats), eps

        # Seeds differ per actor and per restart, so a restarted actor does not replay the
        # trajectories of its previous life.
        key = jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(t.seed), 1000 + self.index), self.incarnation)
        key, k_env = jax.random.split(key)
        # The actors of a run build the same programs: one compiles, the others load it (compile_once).
        carry = first_call(init_carry_program(env, agent, t.num_envs), k_env, what="the env reset",
                           stopping=self.stopping.is_set)
        tail = S.init_tail(env.spec, cfg.network.hidden, t.num_envs, t.burn_in, t.reset_every_rollout)
        copy = lambda tree: jax.tree_util.tree_map(lambda x: jax.numpy.array(x, copy=True), tree)
        self.table_spec = table_spec(cfg, env.spec, critic_hidden)
        return jax.jit(act, donate_argnums=(1, 2)), copy(carry), copy(tail), key

    def _connect_replay(self):
        client = ReplayClient(self._replay_resolve(), token=self._token, timeout=self.sc.connect_timeout_s,
                              **RC.client_tls(self.sc))
        self._client = client
        info = client.info()
        self.global_inserts = max(self.global_inserts, int(info.inserts))
        request_bytes = self.cfg.train.num_envs * self.table_spec.sequence_nbytes
        # At most two rollouts unacknowledged: a rate-limited replay holds the actor back
        # instead of letting it run ahead with ever staler parameters. The spec goes with the
        # first request, so a table started without one adopts it and a different one is refused.
        # A writer that carries on where the failed one stopped: same id and numbers, so what
        # it resends (never acknowledged, or acknowledged by a replay that crashed before its
        # checkpoint) is stored exactly once.
        writer = client.writer(max_in_flight_bytes=2 * request_bytes + 4096, timeout=_INSERT_WAIT_S,
                               spec=self.table_spec, max_unconfirmed_bytes=self.sc.replay_resend_bytes,
                               resume=self._handover, id_prefix=self._incarnation_prefix(self.incarnation))
        self._writer, self._handover = writer, None

    def _first_connect(self) -> None:
        deadline = time.monotonic() + self.sc.reconnect_timeout_s
        while True:
            if self._watchdog is not None:
                self._watchdog.beat("inserting a rollout")
            try:
                self._connect_replay()
                return
            except grpc.RpcError as err:
                self._drop_replay()
                if time.monotonic() > deadline or self.stopping.is_set():
                    raise RuntimeError(f"actor{self.index}: replay unreachable: {err.code().name}") from err
                time.sleep(0.5)

    def _wait_for_params(self):
        deadline = time.monotonic() + self.sc.reconnect_timeout_s
        while not self.stopping.is_set():
            try:
                answer = self.params.fetch()
                if answer.params is not None:
                    return answer
            except grpc.RpcError as err:
                if time.monotonic() > deadline:
                    raise RuntimeError(f"actor{self.index}: no parameters from the learner: {err.code().name}") from err
                self.params.reset()
            time.sleep(0.2)
        return None

    # -- loop ----------------------------------------------------------------------
    def main(self) -> None:
        t = self.cfg.train
        self.state = "compiling"
        act, carry, tail, key = self._build()
        self.state = "connecting"
        answer = self._wait_for_params()
        if answer is None:
            return
        params, self.param_version = jax.device_put(answer.params), answer.version
        self._first_connect()
        if self._give_back is not None and self.writer_prefix and self.incarnation > 1:
            # Counted after fencing the earlier incarnations' writers: one alive behind a
            # partition cannot store what is given back here and run again.
            earlier = [self._incarnation_prefix(i) for i in range(1, self.incarnation)]
            stored = int(self._client.info(writer_prefix=self.writer_prefix,
                                           fence_writer_prefixes=earlier).prefix_sequences)
            returned = self._give_back(stored)
            if returned:
                self.log.info("gave back %d sequences claimed by an earlier incarnation and never stored "
                              "(replay holds %d of this role's); they are run again", returned, stored)
        sync = RC.param_sync_steps(self.cfg, self.sc)
        since_sync = 0
        steps_per_rollout = t.num_envs * t.num_steps
        self.state = "acting"
        self.log.info("acting: incarnation %d, parameters v%d, replay at %s, %d inserts so far, writer %s",
                      self.incarnation, self.param_version, self._client.target, self.global_inserts,
                      self._writer.writer_id)
        self._watchdog = self.stall_watchdog(t.watchdog_s, self.metrics).start()
        try:
            while not self.stopping.is_set():
                self._watchdog.beat(f"rollout {self.rollouts}")
                # The global env step this rollout starts at, as the fused trainer counts it.
                env_step = self.global_inserts * t.num_steps
                if self._claim is not None:
                    before = self._claim(t.num_envs)
                    while before == HELD and not self.stopping.is_set():
                        self._watchdog.beat("held")
                        self.state = "held"
                        self.stopping.wait(0.2)
                        before = self._claim(t.num_envs)
                    if before == HELD:  # stopped while held: nothing was claimed
                        break
                    if before == STALE:
                        self.log.error("incarnation %d of actor%d: the role has started again since (this one was "
                                       "cut off): its claims were given back, its writers fenced; stopping",
                                       self.incarnation, self.index)
                        self.state = "stale"
                        break
                    self.state = "acting"
                    if before is None:
                        self.log.info("run complete: the run's env steps are all claimed")
                        self._keep_writer_until_stopped()
                        break
                    env_step = before * t.num_steps
                if since_sync >= sync:
                    self.params.request()
                    since_sync = 0
                fresh = self.params.take()
                if fresh is not None:
                    params, self.param_version = jax.device_put(fresh.params), fresh.version
                key, k = jax.random.split(key)
                args = (params, carry, tail, env_step, k, self.param_version)
                if self.rollouts == 0:
                    carry, tail, seqs, summary, eps = first_call(act, *args, what="act", beat=self._watchdog.beat,
                                                                 stopping=self.stopping.is_set)
                else:
                    carry, tail, seqs, summary, eps = act(*args)
                batch = {name: np.asarray(v) for name, v in jax.device_get(seqs).items()}
                self._insert(batch)
                self.rollouts += 1
                self.env_steps += steps_per_rollout
                since_sync += steps_per_rollout
                row = {k2: float(v) for k2, v in jax.device_get(summary).items()}
                row.update(eps=float(eps), env_step=env_step, param_version=self.param_version, time=time.time())
                with self._stats_lock:
                    self._stats.append(row)
                if self.metrics is not None:
                    self.metrics.inc_env_steps(steps_per_rollout)
                    self.metrics.inc_episodes(row.get("episodes", 0.0))
                    self.metrics.set_param_version(self.param_version)
                    self.metrics.set_epsilon(row["eps"])
        finally:
            self._watchdog.stop()
            self._drop_replay()
            self.params.close()
            self.state = "stopped"

    def _insert(self, batch) -> None:
        """Send one rollout's sequences; on a replay that is gone for good (the writer's own
        reconnects exhausted), resolve the address again and carry on with a new stream."""
        deadline = time.monotonic() + self.sc.reconnect_timeout_s
        while True:
            try:
                if self._writer is None:
                    self._connect_replay()
                self._writer.append_batch(batch)
                n = len(batch["valid"])
                self.inserted += n
                self._note_acks(n)
                return
            except grpc.RpcError as err:
                if not grpc_common.is_retryable(err) and err.code() not in (
                        grpc.StatusCode.CANCELLED, grpc.StatusCode.DEADLINE_EXCEEDED, grpc.StatusCode.INTERNAL):
                    raise
                failure = err.code().name
            except (RuntimeError, TimeoutError) as err:  # the stream ended with requests unacknowledged
                failure = str(err)
            self._detach_replay()
            if self.stopping.is_set():
                return
            if time.monotonic() > deadline:
                raise RuntimeError(f"actor{self.index}: replay unreachable for {self.sc.reconnect_timeout_s:.0f}s "
                                   f"({failure})")
            self.log.warning("replay stream failed (%s); reconnecting", failure)
            time.sleep(0.5)

    def _keep_writer_until_stopped(self) -> None:
        """The budget is spent, but what this actor's writer keeps for a resend is not yet in
        a checkpoint: keep it (reconnecting to a replay that restarted, so the resend
        happens) until the driver stops the actors, after which replay's final checkpoint
        holds everything. Closing it here dropped those inserts if replay crashed next."""
        self.state = "finished"
        self.finished = True  # done acting: the driver need not wait for this actor
        while not self.stopping.wait(1.0):
            if self._watchdog is not None:
                self._watchdog.beat("finished, keeping the writer for a resend")
            writer = self._writer
            if writer is not None and not writer.failed:
                continue
            try:
                self._detach_replay()
                self._connect_replay()
            except grpc.RpcError as err:
                self.log.info("keeping the writer for a resend: replay %s; again in 1 s", err.code().name)

    def _detach_replay(self) -> None:
        """A stream that failed for good: keep what its writer holds for the next one."""
        if self._writer is not None:
            self._handover = self._writer.detach()
        if self._client is not None:
            self._client.close()
        self._client = self._writer = None

    def _drop_replay(self) -> None:
        """The actor stops: what no replay acknowledged by now is lost, and counted."""
        writer = self._writer
        if writer is not None:
            self._close_writer()
            self._note_writer(writer.writer_id, writer.acked_sequences)
        elif self._handover is not None:
            self._note_writer(self._handover.numbering.writer_id, self._handover.acked_sequences)
            self._handover = None
        if self._client is not None:
            self._client.close()
        self._client = self._writer = None

    def _incarnation_prefix(self, incarnation: int) -> str:
        """Writer ids of one incarnation of this role ("" without a role prefix)."""
        return f"{self.writer_prefix}{incarnation}." if self.writer_prefix else ""

    def _note_writer(self, writer_id: str, acked: int) -> None:
        self.lost = max(0, self.inserted - acked)
        if self.lost:
            self.log.warning("%d sequences sent were never acknowledged (writer %s)", self.lost, writer_id)

    def _note_acks(self, sent: int) -> None:
        # Our own rollout counts before its ack arrives (the fused trainer counts a rollout's
        # steps as soon as it ran); acks bring the other actors' inserts in.
        self.global_inserts += sent
        if self._writer.acked_keys:
            first, count = self._writer.acked_keys[-1]
            self.global_inserts = max(self.global_inserts, first + count)

    def _close_writer(self) -> None:
        writer, self._writer = self._writer, None
        if writer is None:
            return
        try:
            writer.close(timeout=5.0)
        except (grpc.RpcError, RuntimeError, TimeoutError) as err:
            # Blocked by the rate limiter or a dead replay: drop what is unacknowledged.
            self.log.info("closing the replay stream: %s", err)
            writer.__exit__(RuntimeError, None, None)
        self._last_writer = {"writer_id": writer.writer_id, "acked": writer.acked_sequences,
                             "resent": writer.resent_requests, "unconfirmed_bytes": 0}

    # -- driver side ---------------------------------------------------------------
    def drain(self) -> list[dict]:
        with self._stats_lock:
            rows = list(self._stats)
            self._stats.clear()
        return rows

    def _writer_status(self) -> dict:
        """This incarnation's writer: its id, the sequences replay acknowledged, the requests
        it resent to a restarted replay (the driver's summary sets these against replay's
        stored count, per writer)."""
        writer, handover = self._writer, self._handover
        if writer is not None:
            return {"writer_id": writer.writer_id, "acked": writer.acked_sequences,
                    "resent": writer.resent_requests, "unconfirmed_bytes": writer.unconfirmed_bytes,
                    "lost_durable": writer.lost_sequences}
        if handover is not None:
            return {"writer_id": handover.numbering.writer_id, "acked": handover.acked_sequences,
                    "resent": handover.resent_requests,
                    "unconfirmed_bytes": sum(r.size for r in handover.unconfirmed),
                    "lost_durable": handover.lost_sequences}
        return dict(self._last_writer)

    def status(self) -> dict:
        return {
            "index": self.index, "state": self.state, "error": self.error, "finished": self.finished,
            "incarnation": self.incarnation, "rollouts": self.rollouts, "env_steps": self.env_steps,
            "inserted": self.inserted, "lost": self.lost, "global_inserts": self.global_inserts,
            **self._writer_status(),
            "param_version": self.param_version,
            "param_fetches": self.params.fetches, "param_errors": self.params.errors, "pid": os.getpid(),
        }

