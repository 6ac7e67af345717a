"""Helpers for the replay tests: a real server in a subprocess, and sequences that carry
their own id and checksum so corruption and duplication can be detected."""
from __future__ import annotations

import os
from pathlib import Path
import signal
import subprocess
import sys
import threading
import time
import zlib

import grpc
import numpy as np
from ray_head import free_port  # noqa: F401 -- one free_port for the suite's helpers

from services.replay.spec import TableSpec, overcooked_paper_spec, sequence_spec

PAPER = overcooked_paper_spec()
# The same contract with small sizes, for tests where the bytes don't matter.
SMALL = sequence_spec(seq_len=4, num_agents=2, obs_shape=(3,), state_shape=(5,), num_actions=6,
                      hidden=8, critic_hidden=16, obs_dtype="uint8", state_dtype="float32")


class ServerProcess:
    """`python -m services.replay.cli ARGS` until stop(); waits for its ready line."""

    def __init__(self, *args: str, env: dict | None = None, port: int = 0, ready_timeout: float = 120.0):
        self.port = port
        # A token in the developer's environment must not leak into servers meant to run without one.
        inherited = {k: v for k, v in os.environ.items() if k != "DECADQN_TOKEN"}
        self.env = {**inherited, **(env or {})}
        # Tests that are not about auth run without it (the default would generate a token).
        no_auth = "--token-file" not in args and "DECADQN_TOKEN" not in self.env and "--auth" not in args
        args = tuple(a for a in args if a != "--auth")
        self.args = ["--port", str(port), *args, *(["--no-auth"] if no_auth else [])]
        self.lines: list[str] = []
        self.proc = subprocess.Popen([sys.executable, "-m", "services.replay.cli", *self.args],
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=self.env)
        self._ready = threading.Event()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        if not self._ready.wait(ready_timeout):
            code = self.proc.poll()
            self.kill()
            raise RuntimeError(f"replay server did not print its ready line within {ready_timeout:g}s "
                               f"(exit status {code}); its output:\n" + "".join(self.lines))
        line = next(l for l in self.lines if l.startswith("replay serving on"))
        self.target = line.split()[3]
        self.port = int(self.target.rsplit(":", 1)[1])

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.append(line)
            if line.startswith("replay: "):  # printed right after the "serving on" line
                self._ready.set()

    @property
    def output(self) -> str:
        return "".join(self.lines)

    def tail(self, n: int = 40) -> str:
        """The server's last n output lines, for failure messages."""
        return "".join(self.lines[-n:])

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 120.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            raise AssertionError(f"replay server did not exit within {timeout:g}s of signal {sig}; its output:\n"
                                 + self.tail()) from None

    def kill(self) -> int:
        return self.stop(signal.SIGKILL)

    def __enter__(self) -> "ServerProcess":
        return self

    def __exit__(self, *exc) -> None:
        if self.proc.poll() is None:
            self.kill()


def run_cli(*args: str, env: dict | None = None, timeout: float = 120.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "services.replay.cli", *args], capture_output=True, text=True,
                          env={**os.environ, **(env or {})}, timeout=timeout)


def make_sequence(uid: int, spec: TableSpec = PAPER, seed: int | None = None) -> dict[str, np.ndarray]:
    """A valid random sequence whose param_version is its uid (>= 0, < 2**31) and whose
    h0_agents[0, 0] is the low 24 bits of a crc32 of every other byte (exact as a float32)."""
    rng = np.random.default_rng(uid if seed is None else seed)
    seq = {}
    for f in spec.fields:
        if f.name == "param_version":
            continue
        if f.dtype == "bool":
            seq[f.name] = rng.integers(0, 2, f.shape).astype(bool)
        elif f.low is not None and f.high is not None:
            seq[f.name] = rng.integers(int(f.low), int(f.high), f.shape).astype(f.dtype)
        elif f.np_dtype.kind == "f":
            seq[f.name] = rng.standard_normal(f.shape).astype(f.dtype)
        else:
            seq[f.name] = rng.integers(0, 256, f.shape).astype(f.dtype)
    seq["param_version"] = np.asarray(uid, spec["param_version"].np_dtype)
    seq["h0_agents"].flat[0] = _crc(seq)
    return seq


def _crc(seq) -> int:
    crc = 0
    for name in sorted(seq):
        if name != "param_version":
            data = np.array(seq[name])
            if name == "h0_agents":
                data.flat[0] = 0
            crc = zlib.crc32(np.ascontiguousarray(data).tobytes(), crc)
    return crc & 0xFFFFFF


def check_batch(batch: dict[str, np.ndarray]) -> list[int]:
    """The uids of a sampled batch; asserts every sequence's checksum."""
    uids = []
    for i in range(len(batch["param_version"])):
        seq = {name: a[i] for name, a in batch.items() if not name.startswith("_")}
        uid = int(seq["param_version"])
        assert int(seq["h0_agents"].flat[0]) == _crc(seq), f"sequence {uid} corrupted"
        uids.append(uid)
    return uids


def batch_of(uids, spec: TableSpec = PAPER) -> dict[str, np.ndarray]:
    seqs = [make_sequence(u, spec) for u in uids]
    return {name: np.stack([s[name] for s in seqs]) for name in seqs[0]}


def wait_for(predicate, timeout: float = 120.0, interval: float = 0.05, *, what: str = "the condition",
             show=None):
    """predicate()'s first truthy value, polled every `interval`. The limit is generous: a
    wait that succeeds returns as soon as the condition holds, and a loaded machine may take
    many times longer than an idle one. On giving up, says what it waited for, the last
    value seen and show() (e.g. the server's output tail)."""
    deadline = time.monotonic() + timeout
    value = None
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() >= deadline:
            break
        time.sleep(interval)
    extra = f"\n{show()}" if show is not None else ""
    raise AssertionError(f"timed out after {timeout:g}s waiting for {what}; last value: {value!r}{extra}")


def spec_file(tmp_path: Path, spec: TableSpec) -> str:
    import json
    path = tmp_path / "spec.json"
    path.write_text(json.dumps(spec.to_dicts()))
    return str(path)


def status_of(call) -> grpc.StatusCode:
    """The status code of the grpc.RpcError that call() must raise."""
    try:
        call()
    except grpc.RpcError as err:
        return err.code()
    raise AssertionError("the call succeeded")


def raw_insert(target: str):
    """(channel, Insert call) taking request bytes as built, so a test can send exactly what
    it made, and resend it."""
    from services.proto_gen.decadqn.v1 import replay_pb2
    from services.replay.messages import SERVICE_NAME
    from services.rpc import grpc_common

    channel = grpc_common.open_channel(target)
    call = channel.stream_stream(f"/{SERVICE_NAME}/Insert", response_deserializer=replay_pb2.InsertResponse.FromString)
    return channel, call
