"""Run on a host of a netns cluster (`ip netns exec`): what a second run's driver or any
process on the cluster's network can see and do. Prints one JSON line. Probe (below) keeps
one such interpreter on a host for a whole test or benchmark (tests/services/test_multihost.py,
benchmarks/cluster_chaos.py).

    registry GCS NAMESPACE        the run's registry: addresses, starts, claimed sequences
    release GCS NAMESPACE         release the run's hold
    hold GCS NAMESPACE AT         hold the run after AT sequences (claims past it are refused)
    connect ADDRESS replay|params TOKEN|- CA|-   one call; its status code name, or OK
    writer ADDRESS TOKEN CA WRITER_ID  replay's account of one writer (floor, highest, gaps, durable)
    serve                         one of the above per line of stdin (a JSON list), an answer
                                  per line of stdout: one interpreter, one Ray connection, for
                                  the whole test instead of a process per question
"""
from __future__ import annotations

import json
import os
from pathlib import Path
import subprocess
import sys


def main(argv: list[str]) -> dict:
    cmd = argv[0]
    if cmd in ("registry", "release", "hold"):
        import ray

        from services.rpc.addresses import REGISTRY_NAME

        if not ray.is_initialized():
            ray.init(address=argv[1], log_to_driver=False, configure_logging=False)
        reg = ray.get_actor(REGISTRY_NAME, namespace=argv[2])
        if cmd == "release":
            ray.get(reg.hold.remote(None), timeout=60)
            return {"released": True}
        if cmd == "hold":
            ray.get(reg.hold.remote(int(argv[3])), timeout=60)
            return {"held_at": int(argv[3])}
        return {"replay": ray.get(reg.get.remote("replay"), timeout=60),
                "params": ray.get(reg.get.remote("params"), timeout=60),
                "starts": ray.get(reg.starts.remote(), timeout=60),
                "claimed": ray.get(reg.claimed.remote(), timeout=60)}
    import grpc

    if cmd == "writer":
        from services.replay.client import ReplayClient

        address, token, ca, writer_id = argv[1:5]
        with ReplayClient(address, token=token, timeout=20, retries=1, root_cert=ca) as client:
            try:
                w = client.info(writer_id=writer_id).writer
            except grpc.RpcError as err:
                return {"status": err.code().name}
            return {"status": "OK", "floor": int(w.floor), "highest": int(w.highest), "gaps": int(w.gaps),
                    "durable": int(w.durable_number)}
    address, service, token, ca = argv[1], argv[2], argv[3], argv[4]
    tls = {} if ca == "-" else {"root_cert": ca}
    token = None if token == "-" else token
    try:
        if service == "replay":
            from services.replay.client import ReplayClient

            with ReplayClient(address, token=token, timeout=20, retries=1, **tls) as client:
                info = client.info()
                return {"status": "OK", "inserts": int(info.inserts), "samples": int(info.samples),
                        "durable_inserts": int(info.durable_inserts), "last_checkpoint_unix": info.last_checkpoint_unix,
                        "server_id": info.server_id, "writer_gaps": int(info.writer_gaps)}
        from services.params.client import ParameterClient

        with ParameterClient(address, token=token, timeout=20, **tls) as client:
            answer = client.get()
            return {"status": "OK", "version": answer.version}
    except grpc.RpcError as err:
        return {"status": err.code().name}


ANSWER = "probe-answer: "


def serve() -> None:
    for line in sys.stdin:
        try:
            answer = main(json.loads(line))
        except Exception as err:  # noqa: BLE001 - the test shows it; the probe answers the next question
            answer = {"error": f"{type(err).__name__}: {err}"}
        # Ray's own messages may go to stdout too (a node lost): answers carry a mark.
        print(ANSWER + json.dumps(answer), flush=True)


def job_status(said: str) -> str:
    """The state `ray job status` printed (SUCCEEDED, FAILED, STOPPED, RUNNING, ...; ? if none)."""
    import re

    for pattern, status in ((r"Job '[^']+' succeeded", "SUCCEEDED"), (r"Job '[^']+' failed", "FAILED"),
                            (r"Job '[^']+' was stopped", "STOPPED")):
        if re.search(pattern, said):
            return status
    m = re.search(r"Status for job '[^']+': (?:JobStatus\.)?(\w+)", said)
    return m[1] if m else "?"


class Probe:
    """One long-lived probe interpreter on a host of the cluster (`serve`): a question a
    line, an answer a line, so that polling costs no new process."""

    def __init__(self, cluster, host: int, log: Path, env: dict, cwd: str | os.PathLike,
                 python: str = sys.executable):
        self.host, self.log = host, log
        self.proc = subprocess.Popen(cluster.exec(host, [python, __file__, "serve"]), stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, stderr=log.open("w"), text=True, env=env, cwd=cwd)

    def ask(self, *args: str) -> dict:
        """The answer as it came, an {"error": ...} one included."""
        self.proc.stdin.write(json.dumps(list(args)) + "\n")
        self.proc.stdin.flush()
        while True:
            line = self.proc.stdout.readline()
            if not line:
                raise RuntimeError(f"probe on host {self.host} exited ({self.proc.poll()}):\n"
                                   f"{self.log.read_text()[-3000:]}")
            if line.startswith(ANSWER):  # anything else is Ray talking on the probe's stdout
                return json.loads(line[len(ANSWER):])

    def __call__(self, *args: str) -> dict:
        answer = self.ask(*args)
        if "error" in answer:
            raise RuntimeError(f"probe {args} on host {self.host}: {answer['error']}")
        return answer

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.stdin.close()
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)


if __name__ == "__main__":
    if sys.argv[1:] == ["serve"]:
        serve()
    else:
        print(json.dumps(main(sys.argv[1:])), flush=True)
