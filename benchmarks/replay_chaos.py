"""Replay chaos on real hosts: a replay server SIGKILLed, cut off and slowed while writers
stream to it over a network, then every stored sequence checked against what was appended.

    sudo .venv/bin/python benchmarks/replay_chaos.py    # 100k sequences, 45 kills, 10 partitions (5 with a kill)
    sudo .venv/bin/python benchmarks/replay_chaos.py --sequences 3000 --kills 3 --partitions 1 --slow 1

Two network-namespace hosts on a private bridge (deploy/netns/netns_cluster.py): the replay
server (`python -m services.replay.cli`, token, durable checkpoints every
--checkpoint-interval s) on the first, the writers (threads of one process, each streaming
stacked batches through the public ReplayClient/ReplayWriter API with durable
acknowledgements, and reconnecting as an actor does: a failed stream's writer is detached
and a new one resumes it) on the second. While they stream, a seeded random schedule
(--seed: the same events in the same order on a rerun) applies:

* kill: the server SIGKILLed and started again on the same port and checkpoint directory
  (it restores its newest checkpoint; what it acknowledged after that is resent);
* partition: the server host's link taken down for --partition-s (default 35 s, longer than
  the 20 s + 10 s keepalive): packets dropped, no reset; the server lives on; then healed;
  every other partition also SIGKILLs the server half-way through it (a host that died
  while unreachable), restarted once the link is back;
* slow: the server host's egress held to --slow-rate by a token bucket for --slow-s.

The claim: every sequence a writer appended is stored exactly once, uncorrupted (stored =
appended = acknowledged, 0 duplicates, 0 lost), and no writer fails or hangs. Refuted by
any lost, duplicated or corrupted sequence, a writer error, or a writer that has not
finished --finish-s after the chaos ends. The check reads the server's final checkpoint
(written by its clean stop) with the replay's own loader and recomputes each sequence's
checksum. Writers stop appending at the table's capacity, so nothing is evicted.

Needs root (namespaces, a bridge, tc). Prints one JSON object (and writes it to --out).
"""
from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
import random
import secrets
import signal
import subprocess
import sys
import tempfile
import threading
import time
import zlib

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "deploy" / "netns"))

PORT = 50051
STOP_FILE, STATUS_FILE = "stop", "writers.json"


def small_spec():
    from services.replay.spec import sequence_spec

    return sequence_spec(seq_len=4, num_agents=2, obs_shape=(3,), state_shape=(5,), num_actions=6,
                         hidden=8, critic_hidden=16, obs_dtype="uint8", state_dtype="float32")


def _crc(row: dict) -> int:
    crc = 0
    for name in sorted(row):
        if name == "param_version":
            continue
        data = np.array(row[name])
        if name == "h0_agents":
            data.flat[0] = 0
        crc = zlib.crc32(np.ascontiguousarray(data).tobytes(), crc)
    return crc & 0xFFFFFF  # exact in a float32


def make_batch(spec, uids: np.ndarray) -> dict:
    """Sequences whose param_version is their uid and whose h0_agents[0, 0] is a checksum
    of everything else in them."""
    rng = np.random.default_rng(int(uids[0]))
    n = len(uids)
    batch = {}
    for f in spec.fields:
        shape = (n, *f.shape)
        if f.dtype == "bool":
            batch[f.name] = rng.integers(0, 2, shape).astype(bool)
        elif f.low is not None and f.high is not None:
            batch[f.name] = rng.integers(int(f.low), int(f.high), shape).astype(f.dtype)
        elif f.np_dtype.kind == "f":
            batch[f.name] = rng.standard_normal(shape).astype(f.dtype)
        else:
            batch[f.name] = rng.integers(0, 256, shape).astype(f.dtype)
    batch["param_version"] = uids.astype(spec["param_version"].np_dtype)
    for i in range(n):
        batch["h0_agents"][i].flat[0] = _crc({k: v[i] for k, v in batch.items()})
    return batch


def check_rows(arrays: dict) -> tuple[list[int], int]:
    """The uids of stored sequences and how many fail their checksum."""
    uids, corrupt = [], 0
    for i in range(len(arrays["param_version"])):
        row = {k: v[i] for k, v in arrays.items()}
        uids.append(int(row["param_version"]))
        corrupt += int(row["h0_agents"].flat[0]) != _crc(row)
    return uids, corrupt


# -- the writers' host ---------------------------------------------------------------------
def writers_main(args) -> int:
    """K writer threads; each streams batches of uids k*STRIDE + 0, 1, 2, ... until the stop
    file appears or it reaches its share of the table; a status file says how far they are."""
    import grpc

    from services.replay.client import ReplayClient

    spec = small_spec()
    work = Path(args.work)
    token = (work / "token").read_text().strip()
    share = args.capacity // args.writers
    stride = 1 << 24
    lock = threading.Lock()
    stats = [{"appended": 0, "acked": 0, "resent": 0, "duplicates": 0, "reconnects": 0, "error": None,
              "done": False, "last_failure": ""} for _ in range(args.writers)]

    def connect(state):
        client = ReplayClient(args.target, token=token, timeout=args.rpc_timeout, retries=args.retries)
        writer = client.writer(batch_sequences=args.batch, max_in_flight_bytes=4 * args.batch * spec.sequence_nbytes
                               + 4096, max_unconfirmed_bytes=args.unconfirmed_bytes, timeout=args.insert_wait,
                               spec=spec, resume=state, id_prefix=f"chaos-w{k_of[threading.get_ident()]}-")
        return client, writer

    k_of: dict[int, int] = {}

    def one(k: int) -> None:
        k_of[threading.get_ident()] = k
        st = stats[k]
        client = writer = state = None
        sent = 0

        def drop(err) -> None:
            nonlocal client, writer, state
            st["reconnects"] += 1
            st["last_failure"] = str(getattr(err, "code", lambda: err)())[:200]
            if writer is not None:
                state = writer.detach()
            if client is not None:
                client.close()
            client = writer = None
            time.sleep(0.5)

        began = time.monotonic()
        try:
            while sent < share and not (work / STOP_FILE).exists():
                if args.rate:  # paced, so that the stream goes on through every event
                    ahead = sent - args.rate / args.writers * (time.monotonic() - began)
                    if ahead > 0:
                        time.sleep(min(1.0, ahead / (args.rate / args.writers)))
                        continue
                n = min(args.batch, share - sent)
                batch = make_batch(spec, np.arange(k * stride + sent, k * stride + sent + n))
                while True:
                    try:
                        if writer is None:
                            client, writer = connect(state)
                            state = None
                        writer.append_batch(batch)
                        break
                    except (grpc.RpcError, RuntimeError, TimeoutError) as err:
                        drop(err)
                sent += n
                st["appended"] = sent
                st["acked"], st["resent"] = writer.acked_sequences, writer.resent_requests
            # Everything appended acknowledged, then held until a checkpoint holds it: the
            # writer forgets nothing a later kill would need resent.
            deadline = time.monotonic() + args.finish_s
            while True:
                try:
                    if writer is None:
                        client, writer = connect(state)
                        state = None
                    writer.flush(timeout=args.rpc_timeout * 3)
                    info = client.info(writer_id=writer.writer_id, retry=False)
                    if writer.unconfirmed_bytes == 0 or info.writer.durable_number >= info.writer.highest:
                        writer.close(timeout=args.rpc_timeout * 3)
                        break
                    time.sleep(0.5)
                except (grpc.RpcError, RuntimeError, TimeoutError) as err:
                    if time.monotonic() > deadline:
                        raise
                    drop(err)
            st.update(acked=writer.acked_sequences, resent=writer.resent_requests, duplicates=writer.duplicates,
                      done=True)
        except Exception as err:  # noqa: BLE001 -- a writer's failure is the benchmark's finding
            st["error"] = f"{type(err).__name__}: {err}"[:500]

    threads = [threading.Thread(target=one, args=(k,), daemon=True) for k in range(args.writers)]
    for t in threads:
        t.start()
    while any(t.is_alive() for t in threads):
        with lock:
            _write_json(work / STATUS_FILE, {"writers": stats, "time": time.time()})
        time.sleep(0.5)
    _write_json(work / STATUS_FILE, {"writers": stats, "time": time.time(), "exited": True})
    return 0


def _write_json(path: Path, data) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data))
    os.replace(tmp, path)


# -- the controller (root namespace) ------------------------------------------------------
class Server:
    """The replay server on host 0; start() waits for its ready line."""

    def __init__(self, cluster, work: Path, args):
        self.cluster, self.work, self.args = cluster, work, args
        self.proc = None
        self.starts = 0
        self.log = work / "server.log"

    def start(self, timeout: float = 180.0) -> None:
        a = self.args
        cmd = self.cluster.exec(0, [sys.executable, "-m", "services.replay.cli", "--host", self.cluster.address(0),
                                    "--port", str(PORT), "--token-file", str(self.work / "token"), "--plaintext",
                                    "--spec", str(self.work / "spec.json"), "--max-size", str(a.capacity),
                                    "--checkpoint-dir", str(self.work / "ckpt"),
                                    "--checkpoint-interval", str(a.checkpoint_interval), "--log-level", "WARNING"])
        f = self.log.open("a")
        f.write(f"--- start {self.starts + 1} at {time.time():.3f}\n")
        f.flush()
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=f, text=True, cwd=REPO,
                                     env={**os.environ, "PYTHONPATH": str(REPO)})
        # A server that says nothing must not hold the benchmark: killed at the deadline,
        # which ends the read below.
        timer = threading.Timer(timeout, self.proc.kill)
        timer.start()
        try:
            for line in self.proc.stdout:
                f.write(line)
                if line.startswith("replay: "):
                    break
            else:
                raise RuntimeError(f"the replay server exited ({self.proc.wait()}) before serving (or did not start "
                                   f"within {timeout:.0f} s); see {self.log}")
        finally:
            timer.cancel()
        threading.Thread(target=lambda out=self.proc.stdout, f=f: [f.write(x) for x in out], daemon=True).start()
        self.starts += 1

    def kill(self) -> None:
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(30)

    def stop(self) -> int:
        self.proc.send_signal(signal.SIGTERM)
        return self.proc.wait(120)


def read_status(work: Path) -> dict:
    try:
        return json.loads((work / STATUS_FILE).read_text())
    except (OSError, ValueError):
        return {"writers": []}


def plan_events(rng: random.Random, kills: int, partitions: int, slows: int) -> list[str]:
    events = ["kill"] * kills + ["partition"] * partitions + ["slow"] * slows
    rng.shuffle(events)
    return events


def controller_main(args) -> dict:
    from netns_cluster import NetnsCluster

    from services.replay import checkpoint as ckpt

    rng = random.Random(args.seed)
    events = plan_events(rng, args.kills, args.partitions, args.slow)
    if not args.rate:
        # Appending at a pace that spreads --sequences over the events' expected time.
        expected = sum(sum(args.gap_s) / 2 + {"kill": 1.0, "partition": args.partition_s + 1.0,
                                               "slow": args.slow_s}[e] for e in events)
        args.rate = args.sequences / max(expected, 1.0) * 1.1
    work = Path(tempfile.mkdtemp(prefix="rcx-", dir="/tmp"))
    os.chmod(work, 0o755)
    (work / "token").write_text(secrets.token_hex(24))
    (work / "spec.json").write_text(json.dumps(small_spec().to_dicts()))
    cluster = NetnsCluster(prefix=args.prefix, hosts=2, workdir=work / "netns").create()
    server = Server(cluster, work, args)
    writers = None
    done: dict[str, int] = {"kill": 0, "partition": 0, "partition_with_kill": 0, "slow": 0}
    timeline = []
    started = time.monotonic()

    def progress() -> int:
        return sum(w.get("appended", 0) for w in read_status(work)["writers"])

    def note(what: str) -> None:
        timeline.append([round(time.monotonic() - started, 1), what, progress()])
        print(f"[{timeline[-1][0]:7.1f} s] {what} (appended so far {timeline[-1][2]})", flush=True)

    try:
        server.start()
        target = f"{cluster.address(0)}:{PORT}"
        writers = subprocess.Popen(cluster.exec(1, [sys.executable, __file__, "--role", "writers", "--work", str(work),
                                                    "--target", target, "--writers", str(args.writers),
                                                    "--batch", str(args.batch), "--capacity", str(args.capacity),
                                                    "--rpc-timeout", str(args.rpc_timeout),
                                                    "--finish-s", str(args.finish_s), "--rate", str(args.rate)]),
                                   cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)},
                                   stdout=(work / "writers.log").open("w"), stderr=subprocess.STDOUT)
        # The events spread over the stream: the first once writing is under way.
        while progress() < min(args.sequences // 10, 1000):
            if writers.poll() is not None:
                raise RuntimeError(f"the writers exited early: {(work / 'writers.log').read_text()[-3000:]}")
            time.sleep(0.5)
        for event in events:
            time.sleep(rng.uniform(args.gap_s[0], args.gap_s[1]))
            if event == "kill":
                server.kill()
                note("server SIGKILLed")
                server.start()
                note("server restarted")
                done["kill"] += 1
            elif event == "partition":
                with_kill = done["partition"] % 2 == 1
                cluster.link(0, False)
                note("partition: server host's link down")
                if with_kill:
                    time.sleep(args.partition_s / 2)
                    server.kill()
                    note("server SIGKILLed while cut off")
                    time.sleep(args.partition_s / 2)
                else:
                    time.sleep(args.partition_s)
                cluster.link(0, True)
                note("partition healed")
                if with_kill:
                    server.start()
                    note("server restarted")
                    done["partition_with_kill"] += 1
                done["partition"] += 1
            else:
                subprocess.run(cluster.exec(0, ["tc", "qdisc", "replace", "dev", "eth0", "root", "tbf", "rate",
                                                args.slow_rate, "burst", "32kbit", "latency", "400ms"]), check=True)
                note(f"slow link: {args.slow_rate}")
                time.sleep(args.slow_s)
                subprocess.run(cluster.exec(0, ["tc", "qdisc", "del", "dev", "eth0", "root"]), check=True)
                note("slow link ended")
                done["slow"] += 1
        # Enough sequences, then the writers stop, flush and wait for a checkpoint to hold it all.
        while progress() < args.sequences and writers.poll() is None:
            time.sleep(0.5)
        (work / STOP_FILE).touch()
        note("writers told to finish")
        try:
            writers.wait(args.finish_s + 60)
        except subprocess.TimeoutExpired:
            writers.kill()
            raise RuntimeError(f"the writers did not finish within {args.finish_s + 60:.0f} s of the stop; "
                               f"status {read_status(work)}\n{(work / 'writers.log').read_text()[-3000:]}") from None
        note("writers finished")
        rc = server.stop()
        note(f"server stopped (exit {rc})")
        status = read_status(work)["writers"]
        saved = ckpt.Checkpointer(work / "ckpt").list("replay")
        if not saved:
            raise RuntimeError(f"the server's clean stop left no checkpoint; see {server.log}")
        newest = saved[-1]
        meta, _, arrays = ckpt.load(newest)
        uids, corrupt = check_rows(arrays)
        stride = 1 << 24
        appended = {k * stride + i for k, w in enumerate(status) for i in range(w["appended"])}
        stored = set(uids)
        result = {
            "claim": "every appended sequence stored exactly once, uncorrupted, no writer failed or hung",
            "seed": args.seed, "writers": args.writers, "batch": args.batch,
            "appended": len(appended), "acknowledged": sum(w["acked"] for w in status), "stored": len(uids),
            "duplicates": len(uids) - len(stored), "lost": len(appended - stored),
            "stored_never_appended": len(stored - appended), "corrupted": corrupt,
            "writer_errors": [w["error"] for w in status if w["error"]],
            "writers_done": sum(bool(w["done"]) for w in status),
            "resent_requests": sum(w["resent"] for w in status),
            "duplicate_acks": sum(w["duplicates"] for w in status),
            "reconnects": sum(w["reconnects"] for w in status),
            "kills": done["kill"] + done["partition_with_kill"], "kills_outside_partitions": done["kill"],
            "partitions": done["partition"], "partitions_with_kill": done["partition_with_kill"],
            "rate": round(args.rate, 1), "partition_s": args.partition_s, "slow_periods": done["slow"],
            "slow_rate": args.slow_rate,
            "server_starts": server.starts, "checkpoint": newest.name, "checkpoint_inserts": meta.get("inserts"),
            "wall_s": round(time.monotonic() - started, 1), "timeline": timeline,
        }
        result["holds"] = (result["lost"] == 0 and result["duplicates"] == 0 and result["corrupted"] == 0
                           and result["stored_never_appended"] == 0 and not result["writer_errors"]
                           and result["writers_done"] == args.writers and result["acknowledged"] == result["appended"])
        return result
    finally:
        if writers is not None and writers.poll() is None:
            writers.kill()
        if server.proc is not None and server.proc.poll() is None:
            server.proc.kill()
        cluster.destroy()
        if args.keep:
            print(f"kept: {work}", file=sys.stderr)
        else:
            import shutil

            shutil.rmtree(work, ignore_errors=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--role", choices=["controller", "writers"], default="controller", help=argparse.SUPPRESS)
    ap.add_argument("--work", help=argparse.SUPPRESS)
    ap.add_argument("--target", help=argparse.SUPPRESS)
    ap.add_argument("--sequences", type=int, default=100_000, help="at least this many appended in all")
    ap.add_argument("--kills", type=int, default=45, help="SIGKILLs of a reachable server (partitions add more)")
    ap.add_argument("--partitions", type=int, default=10, help="half of them with a kill while cut off")
    ap.add_argument("--partition-s", type=float, default=35.0)
    ap.add_argument("--slow", type=int, default=3, help="periods of a slow link")
    ap.add_argument("--slow-s", type=float, default=8.0)
    ap.add_argument("--slow-rate", default="200kbit", help="below the writers' byte rate: the stream backs up")
    ap.add_argument("--gap-s", type=float, nargs=2, default=(1.0, 4.0), help="wait between events (uniform)")
    ap.add_argument("--writers", type=int, default=8)
    ap.add_argument("--batch", type=int, default=16, help="sequences per insert request")
    ap.add_argument("--capacity", type=int, default=0, help="table size (default 3x --sequences)")
    ap.add_argument("--checkpoint-interval", type=float, default=2.0)
    ap.add_argument("--rpc-timeout", type=float, default=10.0)
    ap.add_argument("--retries", type=int, default=8)
    ap.add_argument("--insert-wait", type=float, default=600.0)
    ap.add_argument("--unconfirmed-bytes", type=int, default=256 << 20)
    ap.add_argument("--finish-s", type=float, default=300.0)
    ap.add_argument("--rate", type=float, default=0.0,
                    help="sequences/s appended in all (default: --sequences spread over the events' expected time)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--prefix", default="rcx", help="names of the namespaces and links")
    ap.add_argument("--keep", action="store_true", help="keep the working directory (logs, checkpoints)")
    ap.add_argument("--out", type=Path, help="also write the JSON here")
    args = ap.parse_args(argv)
    args.capacity = args.capacity or 3 * args.sequences
    if args.role == "writers":
        return writers_main(args)
    # SIGTERM (a timeout, Ctrl-C's cousin) unwinds like an exception: the hosts are removed.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    result = controller_main(args)
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    return 0 if result["holds"] else 1


if __name__ == "__main__":
    sys.exit(main())
