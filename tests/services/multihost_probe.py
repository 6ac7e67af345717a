"""Run on a host of the test's cluster (`ip netns exec`): what a second run's driver or
any process on the cluster's network can see and do. Prints one JSON line.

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


if __name__ == "__main__":
    if sys.argv[1:] == ["serve"]:
        serve()
    else:
        print(json.dumps(main(sys.argv[1:])), flush=True)
