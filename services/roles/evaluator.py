"""The evaluator role: greedy decentralized test episodes with the latest parameters.

Every `test_interval` env steps (as the learner reports them) it pulls the newest Q_i and
runs the core's `make_evaluate` with the fused trainer's test key, so a test row means the
same in every mode: OvercookedV2's sparse return, SMAX's win rate, plus the shaped return.
"""
from __future__ import annotations

import os
import threading
import time

import grpc
import jax

from decadqn_core import config as C
from decadqn_core.envs import make_env
from decadqn_core.fused import eval_key
from decadqn_core.rollout import make_tests, random_keys
from decadqn_core.update import build
from services import run_config as RC
from services.params.client import VariableClient
from services.roles.role_base import Worker, role_logger


class EvaluatorLoop(Worker):
    def __init__(self, cfg: C.Config, *, params_resolve, token: str | None, next_test: int = 0,
                 run_dir: str | None = None, metrics=None):
        self.log = role_logger(run_dir, "evaluator")
        super().__init__("evaluator", self.log)
        self.cfg, self.sc = cfg, RC.parse(cfg)
        self.params = VariableClient(params_resolve, token=token, timeout=self.sc.connect_timeout_s,
                                     **RC.client_tls(self.sc))
        self.next_test = next_test
        self.state = "starting"
        self._rows: list[dict] = []
        self._lock = threading.Lock()  # one evaluation at a time: the loop's or a final one
        self._pull_lock = threading.Lock()
        self._evaluate = self._evaluate_random = None
        self._agent_params = None
        self._version = -1
        self.metrics = metrics

    def main(self) -> None:
        cfg = self.cfg
        self.state = "compiling"
        env = make_env(cfg.env)
        agent = build(cfg, env.spec).model.agent
        self._evaluate, self._evaluate_random = make_tests(env, agent, cfg.train.test_episodes, cfg.train.test_eps)
        self.state = "waiting"
        interval = cfg.train.test_interval
        while not self.stopping.wait(0.5):
            try:
                answer = self._pull()
            except grpc.RpcError as err:  # learner restarting: try again on the next tick
                self.log.info("parameter service: %s", err.code().name)
                self.params.reset()
                continue
            if self._agent_params is None or answer.env_steps < self.next_test:
                continue
            self.test(answer.env_steps)
            # The next multiple of the interval after this step, as the fused trainer would.
            self.next_test = (answer.env_steps // interval + 1) * interval

    def _pull(self):
        with self._pull_lock:
            answer = self.params.fetch()
            if answer.params is not None:
                self._agent_params = jax.device_put(answer.params)
                self._version = answer.version
            return answer

    def test(self, env_steps: int) -> dict:
        with self._lock:
            self.state = "testing"
            started = time.perf_counter()
            res = jax.device_get(self._evaluate(self._agent_params, eval_key(self.cfg, int(env_steps))))
            row = {"kind": "test", "env_steps": int(env_steps), "grad_steps": int(self._version),
                   **{k: float(v) for k, v in res.items()}, "eval_s": time.perf_counter() - started}
            self._rows.append(row)
            if self.metrics is not None:
                self.metrics.observe_row(row)
                self.metrics.set_param_version(self._version)
            self.state = "waiting"
            self.log.info("test at %d env steps (parameters v%d): %s", env_steps, self._version, row)
            return row

    def final_test(self, env_steps: int, timeout: float = 120.0) -> dict:
        """A test with the newest parameters now (the end of the run)."""
        deadline = time.monotonic() + timeout
        while self._evaluate is None or self._agent_params is None:
            if self.error or time.monotonic() > deadline:
                raise RuntimeError(f"evaluator not ready for the final test: {self.error or self.state}")
            time.sleep(0.2)
        self._pull()
        return self.test(env_steps)

    def random_baseline(self, env_steps: int) -> dict:
        """The uniformly random policy under the final test's protocol and key (the fused
        trainer's FusedTrainer.random_baseline): what the learned return is read against."""
        if self._evaluate_random is None or self._agent_params is None:
            return {}
        with self._lock:
            res = jax.device_get(self._evaluate_random(self._agent_params, eval_key(self.cfg, int(env_steps))))
        return random_keys(res)

    def drain(self) -> list[dict]:
        rows, self._rows = self._rows, []
        return rows

    def status(self) -> dict:
        return {"state": self.state, "error": self.error, "finished": self.finished, "next_test": self.next_test,
                "version": self._version, "pid": os.getpid()}
