"""Chaos on a cluster run across real hosts: every role's host killed, partitioned and
slowed on a seeded random schedule while the run trains with TLS; then its accounts.

    sudo .venv/bin/python benchmarks/cluster_chaos.py --duration 600 --out docs/results/cluster_chaos
    sudo .venv/bin/python benchmarks/cluster_chaos.py --events partition_services,blip --actors 1 --actor-hosts 0 \
        --head-actors --partition-s 35  # CI's form (tests/services/test_cluster_chaos.py)

Hosts are network namespaces on a private bridge (deploy/netns/netns_cluster.py), each its
own Ray node, with Ray's token authentication on: h0 the head (GCS, the job's driver and
the run's registry), --services-hosts hosts offering `decadqn_services` (learner and
replay, packed together: one holds them, the others are spares), --actor-hosts hosts
offering `decadqn_actors` (the actors, spread; the head offers it too with --head-actors).
One cluster run is submitted with `ray job submit`, every link of it under TLS (a CA and a
server certificate naming the hosts' addresses), checkpoints in a run directory every host
shares. While it trains, events drawn by --seed (the same kinds, targets and gaps in the
same order on a rerun) hit it one at a time, each once the run has recovered from the last
(every role answering through the registry, the actors claiming again):

* kill_services / kill_actor: every process on the host holding the learner and replay /
  an actor SIGKILLed at once (a lost machine); a fresh Ray node starts on it (a
  replacement machine) and the roles restart there or on a spare from their checkpoints;
* partition_services / partition_actor: the host's link down for --partition-s (default
  45 s, longer than the services' 20 s + 10 s gRPC keepalive and Ray's node health check):
  packets dropped, no reset, its processes alive behind it. Ray declares the node dead and
  restarts its roles elsewhere while the old ones still run: the old replay and learner are
  fenced off their checkpoint directories, the old actor's writer off replay. Healed, the
  dead node's Ray exits and a fresh one starts;
* blip: any host's link, the head's included, down for --blip-s (default 8 s): shorter
  than every timeout, so nothing restarts and every stream must ride over it (the head is
  never killed or partitioned for long: without GCS fault tolerance the cluster ends with
  its head);
* slow: a non-head host's egress held to --slow-rate for --slow-s (tc tbf).

The run is paced: the registry's hold keeps it from claiming its budget before the chaos
has run for --duration seconds, so the events meet a run in progress, never a finished one.

The claim: the run completes (the job SUCCEEDED, summary `completed`, no failure) and its
accounts are exact: every acknowledged sequence stored (lost 0, gaps 0, stored =
acknowledged + stored_unheard), replay's inserts the run's total, the learner's gradient
steps its target, env steps the configured total. Refuted by any of those, a failed job,
or a wait that gives up (the result then says what it waited for, with every role's log
tail). Needs root (namespaces, a bridge, tc). Prints one JSON object; --out writes it and
a README table there.
"""
from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
import random
import re
import shutil
import subprocess
import sys
import time
import traceback

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "deploy" / "netns"))

from cluster_probe import Probe  # noqa: E402
from cluster_probe import job_status as cluster_job_status  # noqa: E402
from netns_cluster import NetnsCluster, make_tls, remove_stale_clusters  # noqa: E402

BIN = Path(sys.executable).parent
RAY, DECADQN = str(BIN / "ray"), str(BIN / "decadqn")
PRESET = "configs/smoke/overcooked_v2_cramped_room.yaml"
KINDS = ("kill_services", "kill_actor", "partition_services", "partition_actor", "blip", "slow")


class ChaosFailed(RuntimeError):
    pass


def _sets(args, runs: Path, certs: dict) -> list[str]:
    return [f"train.total_timesteps={args.total}", "train.test_interval=0", f"run.run_dir={runs}",
            f"services.tls_cert={certs['cert']}", f"services.tls_key={certs['key']}", f"services.tls_ca={certs['ca']}",
            "services.placement.strategy=SPREAD", "services.placement.learner_with_replay=true",
            "services.placement.services_resource=decadqn_services",
            "services.placement.actors_resource=decadqn_actors",
            f"services.learner_checkpoint_interval_s={args.checkpoint_s}",
            f"services.replay_checkpoint_interval_s={args.checkpoint_s}",
            "services.reconnect_timeout_s=900",
            # Every event restarts roles on purpose; a crash loop is not what is measured.
            "services.restart_limit=-1"]


class Chaos:
    def __init__(self, args):
        self.args = args
        self.rng = random.Random(args.seed)
        self.started = time.monotonic()
        self.timeline: list[dict] = []
        self.work = Path(args.work) if args.work else Path(f"/tmp/dqc{os.getpid()}")
        self.runs = self.work / "runs"
        head = [{"decadqn_actors": 1}] if args.head_actors else [{}]
        self.services = list(range(1, 1 + args.services_hosts))
        self.actor_hosts = list(range(1 + args.services_hosts, 1 + args.services_hosts + args.actor_hosts))
        self.resources = (head + [{"decadqn_services": 1}] * args.services_hosts
                          + [{"decadqn_actors": 1}] * args.actor_hosts)
        self.c = NetnsCluster(f"dqc{os.getpid() % 10000}", len(self.resources), workdir=self.work / "netns")
        from decadqn_core import config as C
        from decadqn_core import presets
        from services import run_config as RC

        # The registry counts claims in sequences: one env's rollout of num_steps env steps.
        cfg = C.load(presets.resolve(args.config), [f"train.total_timesteps={args.total}"])
        self.seq_env_steps, self.total_inserts = cfg.train.num_steps, RC.total_inserts(cfg)
        self.job: str | None = None
        self.run: Path | None = None
        self.head_probe: Probe | None = None
        self._polls = 0

    # -- helpers ---------------------------------------------------------------------
    def now(self) -> float:
        return round(time.monotonic() - self.started, 1)

    def note(self, what: str, **extra) -> None:
        self.timeline.append({"t": self.now(), "what": what, **extra})
        print(f"[{self.now():7.1f} s] {what}" + (f" {extra}" if extra else ""), flush=True)

    def on(self, host: int, args: list[str], timeout: float = 180) -> subprocess.CompletedProcess:
        return self.c.run(host, args, timeout=timeout, env={**self.c.env, "PYTHONPATH": str(REPO)}, cwd=REPO)

    def logs(self) -> str:
        out, last = [], []
        if self.run is not None:
            for p in sorted((self.run / "logs").glob("*.log")):
                lines = p.read_text(errors="replace").splitlines()
                out.append(f"--- {p.name} ---\n" + "\n".join(lines[-15:]))
                last.append(f"last of {p.name}: {lines[-1][:300] if lines else '(empty)'}")
        if self.job:
            try:
                r = self.on(0, [RAY, "job", "logs", "--address", self.c.dashboard, self.job], timeout=60)
                out.append("--- job ---\n" + "\n".join((r.stdout + r.stderr).splitlines()[-30:]))
            except (OSError, subprocess.TimeoutExpired) as err:
                out.append(f"--- job --- (its logs could not be read: {err})")
        return "\n".join(out + last)

    def wait(self, predicate, timeout: float, what: str):
        deadline = time.monotonic() + timeout
        while True:
            value = predicate()
            if value:
                return value
            if time.monotonic() > deadline:
                raise ChaosFailed(f"timed out after {timeout:g} s waiting for {what}\n{self.logs()}\n"
                                  f"(timed out waiting for {what})")
            time.sleep(2)

    def job_status(self) -> str:
        r = self.on(0, [RAY, "job", "status", "--address", self.c.dashboard, self.job])
        return cluster_job_status(r.stdout + r.stderr)

    def check_job(self) -> None:
        """Every 15th poll: a job that died without a word fails the benchmark at once."""
        self._polls += 1
        if self._polls % 15 == 0 and self.job_status() in ("FAILED", "STOPPED", "SUCCEEDED"):
            raise ChaosFailed(f"the job ended during the chaos ({self.job_status()}):\n{self.logs()}")

    def driver_log(self) -> str:
        if self.run is None:
            found = sorted(p for p in self.runs.iterdir() if (p / "config.yaml").exists()) if self.runs.exists() else []
            self.run = found[0] if found else None
        log = self.run / "logs" / "driver.log" if self.run is not None else None
        return log.read_text(errors="replace") if log is not None and log.exists() else ""

    def host_of(self, role: str) -> int | None:
        """The host whose last start of `role` its log names (None before its first)."""
        log = self.run / "logs" / f"{role}.log"
        starts = re.findall(rf"{role} start \d+ on node (\S+)", log.read_text(errors="replace")) if log.exists() else []
        return self.c.addresses.index(starts[-1]) if starts and starts[-1] in self.c.addresses else None

    # -- the run's state, through the registry ------------------------------------------
    def registry(self) -> dict | None:
        reg = self.head_probe.ask("registry", self.c.gcs, self.namespace)
        return None if "error" in reg else reg

    def budget(self) -> int:
        return self.total_inserts - 2 * self.args.lead

    def leash(self, reg: dict) -> None:
        """Let the actors claim at most --lead sequences past what they claimed, and, for a
        --duration run, no more of the budget than the chaos's clock has used: the run
        reaches its end only as the chaos does, never before the events."""
        ceiling = self.budget()
        if self.args.events:
            if reg["claimed"] >= ceiling:
                raise ChaosFailed(f"the run claimed {reg['claimed']} sequences, its budget, before the events "
                                  f"ended: raise --total\n{self.logs()}")
        elif self.chaos_started is not None:
            elapsed = time.monotonic() - self.chaos_started
            ceiling = max(self.args.lead, int(ceiling * min(1.0, elapsed / max(self.args.duration, 1.0))))
        self.head_probe.ask("hold", self.c.gcs, self.namespace, str(min(reg["claimed"] + self.args.lead, ceiling)))

    def healthy(self, since_claimed: int, restarted: dict[str, int] | None = None) -> dict | None:
        """The registry answers, replay and params answer through it, every role of
        `restarted` has started again (its count of starts past the one given), and the actors
        claimed past `since_claimed`: the run recovered."""
        self.check_job()
        reg = self.registry()
        if reg is None or not reg.get("replay") or not reg.get("params"):
            return None
        if any(reg["starts"].get(role, 0) <= n for role, n in (restarted or {}).items()):
            self.leash(reg)
            return None
        self.leash(reg)
        for address, service in ((reg["replay"], "replay"), (reg["params"], "params")):
            if self.head_probe.ask("connect", address, service, self.token, self.certs["ca"]).get("status") != "OK":
                return None
        return reg if reg["claimed"] > since_claimed else None

    # -- events ------------------------------------------------------------------------
    def replace_host(self, i: int) -> None:
        """A fresh Ray node on host i (what was on it, if anything, killed first)."""
        self.c.kill_host(i)
        self.c.link(i, True)
        self.c.join(i, 1, self.resources[i])

    def alive(self, i: int) -> bool:
        return self.c.address(i) in self.c.alive_nodes()

    def event(self, kind: str) -> dict:
        a, c = self.args, self.c
        services_host = self.host_of("learner")
        actor_hosts = sorted({h for h in (self.host_of(f"actor{k}") for k in range(a.actors)) if h is not None}
                             - {0})
        if kind in ("kill_services", "partition_services"):
            target = services_host
        elif kind in ("kill_actor", "partition_actor"):
            target = self.rng.choice(actor_hosts) if actor_hosts else None
        elif kind == "blip":
            target = self.rng.randrange(c.count)
        else:
            target = self.rng.choice([i for i in range(1, c.count)])
        if target is None:
            return {"kind": kind, "skipped": "no such host holds a role now"}
        roles = [r for r in ("learner", "replay", *(f"actor{k}" for k in range(a.actors))) if self.host_of(r) == target]
        record = {"kind": kind, "host": c.ns(target), "t": self.now(), "roles_on_host": roles}
        if kind.startswith("kill"):
            c.kill_host(target)
            self.note(f"{kind}: {c.ns(target)} SIGKILLed")
            self.replace_host(target)
            self.note(f"{c.ns(target)}: a fresh Ray node")
        elif kind.startswith("partition") or kind == "blip":
            seconds = a.blip_s if kind == "blip" else a.partition_s
            c.link(target, False)
            self.note(f"{kind}: {c.ns(target)} cut off for {seconds:g} s")
            time.sleep(seconds)
            c.link(target, True)
            record["node_lost"] = self.node_lost(target)
            if record["node_lost"]:
                self.replace_host(target)
            self.note(f"{kind}: {c.ns(target)} healed" + (", its Ray node had ended: a fresh one" if record["node_lost"]
                                                          else ", its Ray node lives on"))
        else:
            subprocess.run(c.exec(target, ["tc", "qdisc", "replace", "dev", "eth0", "root", "tbf", "rate",
                                           a.slow_rate, "burst", "32kbit", "latency", "400ms"]), check=True)
            self.note(f"slow: {c.ns(target)} at {a.slow_rate} for {a.slow_s:g} s")
            time.sleep(a.slow_s)
            subprocess.run(c.exec(target, ["tc", "qdisc", "del", "dev", "eth0", "root"]), check=True)
        return record

    def node_lost(self, i: int, settle_s: float = 10.0) -> bool:
        """Whether host i's Ray node ended over the cut: its `ray start --block` exits when
        the raylet does (Ray declared the node dead, or the raylet gave up on the GCS), or
        the GCS no longer counts it alive."""
        deadline = time.monotonic() + settle_s
        while time.monotonic() < deadline:
            if self.c.procs[i].poll() is not None:
                return True
            time.sleep(1)
        try:
            return self.c.address(i) not in self.c.alive_nodes()
        except (RuntimeError, subprocess.TimeoutExpired):
            return True

    def draw(self) -> str:
        """The next kind from a deck of every kind, reshuffled when empty: a run of
        len(KINDS) events or more meets each kind."""
        if not getattr(self, "_deck", None):
            self._deck = list(KINDS)
            self.rng.shuffle(self._deck)
        return self._deck.pop()

    # -- the whole benchmark ---------------------------------------------------------
    def main(self) -> dict:
        a, c = self.args, self.c
        self.chaos_started = None
        result: dict = {"seed": a.seed, "duration_s": a.duration, "hosts": c.count, "events": []}
        env = {k: v for k, v in os.environ.items() if k not in ("DECADQN_TOKEN", "RAY_ADDRESS")}
        env.update(PYTHONUNBUFFERED="1", PATH=f"{BIN}{os.pathsep}{env.get('PATH', '')}")
        remove_stale_clusters()
        self.work.mkdir(mode=0o700, parents=True, exist_ok=True)
        try:
            c.create()
            self.certs = make_tls(self.work / "tls", c.addresses)
            c.start_ray(env, RAY, cpus=[1] * c.count, resources=self.resources)
            c.wait_nodes(RAY, c.count, 600)
            self.note(f"{c.count} Ray nodes up")
            sets = _sets(a, self.runs, self.certs)
            submit = [RAY, "job", "submit", "--address", c.dashboard, "--working-dir", ".", "--no-wait", "--",
                      "decadqn", "train", "--mode", "cluster", "--config", a.config, "--no-progress",
                      "--hold-at-env-steps", str(a.lead * self.seq_env_steps),
                      "--set", f"services.num_actors={a.actors}",
                      *[x for s in sets for x in ("--set", s)]]
            r = self.on(0, submit)
            if r.returncode != 0:
                raise ChaosFailed(f"ray job submit failed:\n{r.stdout[-3000:]}{r.stderr[-3000:]}")
            self.job = re.search(r"raysubmit_\w+", r.stdout + r.stderr)[0]
            self.wait(lambda: "held at" in self.driver_log(), 900, "the run to start and be held")
            self.namespace = f"decadqn-{self.run.name}"
            self.token = (self.run / "token").read_text().strip()
            self.head_probe = Probe(c, 0, self.work / "probe.log", env={**c.env, "PYTHONPATH": str(REPO)}, cwd=REPO)
            self.note(f"run {self.run.name} held at its start")
            self.chaos_started = time.monotonic()
            reg = self.wait(lambda: self.healthy(0), 600, "the run to claim its first sequences")
            kinds = a.events.split(",") if a.events else None
            n = 0
            while (kinds is not None and n < len(kinds)) or (kinds is None and
                                                             time.monotonic() - self.chaos_started < a.duration):
                gap = self.rng.uniform(*a.gap_s)
                deadline = time.monotonic() + gap
                while time.monotonic() < deadline:
                    self.healthy(0)  # keeps the leash moving
                    time.sleep(2)
                kind = kinds[n] if kinds is not None else self.draw()
                before = self.registry() or reg
                record = self.event(kind)
                if "skipped" not in record:
                    t0 = time.monotonic()
                    # A lost host's roles must have started again somewhere; a cut one's only
                    # if Ray ended its node.
                    must = ({r: before["starts"].get(r, 0) for r in record["roles_on_host"]}
                            if kind.startswith("kill") or record.get("node_lost") else {})
                    reg = self.wait(lambda b=before, m=must: self.healthy(b["claimed"], m), a.recover_s,
                                    f"the run to recover from {kind} on {record['host']} (roles {sorted(must)} to "
                                    f"start again, the actors to claim past {before['claimed']})")
                    record["recovered_s"] = round(time.monotonic() - t0, 1)
                    record["restarted"] = sorted(r for r, n in reg["starts"].items() if n > before["starts"].get(r, 0))
                    self.note(f"recovered in {record['recovered_s']} s", claimed=reg["claimed"],
                              restarted=record["restarted"])
                result["events"].append(record)
                n += 1
            result["chaos_s"] = round(time.monotonic() - self.chaos_started, 1)
            self.head_probe.ask("release", c.gcs, self.namespace)
            self.note("chaos over, the hold released")
            self.wait(lambda: "summary written" in self.driver_log() or self.job_status() in ("FAILED", "STOPPED"),
                      a.finish_s, "the run's summary")
            status = self.wait(lambda: (s := self.job_status()) in ("SUCCEEDED", "FAILED", "STOPPED") and s,
                               300, "the job to finish")
            result.update(self.accounts(status))
        except ChaosFailed as err:
            result.update(failure=str(err)[-12000:], ok=False)
        except Exception:  # noqa: BLE001 - the result says what broke, with the roles' logs
            result.update(failure=f"{traceback.format_exc()[-6000:]}\n{self.logs()[-6000:]}", ok=False)
        finally:
            if self.head_probe is not None:
                self.head_probe.close()
            result["timeline"] = self.timeline
            result["wall_s"] = self.now()
            if a.keep:  # destroy() removes the cluster's directory, Ray's logs with it
                for log in (self.work / "netns").glob("ray*.log"):
                    shutil.copy(log, self.work / log.name)
            c.destroy()
            left = c.leftovers()
            result["left_behind"] = left
            if not a.keep:
                shutil.rmtree(self.work, ignore_errors=True)
        return result

    def accounts(self, status: str) -> dict:
        from decadqn_core import config as C
        from services import run_config as RC

        summary = json.loads((self.run / "summary.json").read_text())
        cfg = C.load(self.run / "config.yaml")
        ins = summary["inserts"]
        checks = {
            "job succeeded": status == "SUCCEEDED",
            "completed, no failure": bool(summary["completed"]) and summary["failure"] is None,
            "lost 0": ins["lost"] == 0,
            "gaps 0": ins["gaps"] == 0,
            "stored = acknowledged + stored_unheard": ins["acknowledged"] + ins["stored_unheard"] == ins["stored"],
            "replay inserts = the run's total": summary["replay"]["inserts"] == RC.total_inserts(cfg),
            "grad steps = target": summary["grad_steps"] == RC.target_grad_steps(cfg),
            "env steps = total": summary["env_steps"] == cfg.train.total_timesteps,
        }
        return {"job": status, "inserts": ins, "replay_inserts": summary["replay"]["inserts"],
                "total_inserts": RC.total_inserts(cfg), "grad_steps": summary["grad_steps"],
                "target_grad_steps": RC.target_grad_steps(cfg), "env_steps": summary["env_steps"],
                "role_starts": summary["role_starts"], "role_nodes": summary["role_nodes"],
                "checks": checks, "ok": all(checks.values()),
                "failure": None if all(checks.values()) else f"{[k for k, v in checks.items() if not v]}\n"
                                                             f"{self.logs()[-8000:]}"}


def write_readme(result: dict, out: Path, argv: list[str]) -> None:
    lines = ["# Cluster chaos: kills, partitions, blips and a slow link on a cluster run with TLS", "",
             f"Made by `sudo .venv/bin/python benchmarks/cluster_chaos.py {' '.join(argv)}` "
             "(the claim and what refutes it: the script's docstring).", "",
             f"Seed {result['seed']}, {result['hosts']} hosts, chaos for {result.get('chaos_s')} s "
             f"({len(result['events'])} events), wall {result['wall_s']} s. "
             f"**{'Every check holds' if result.get('ok') else 'FAILED'}.**", "",
             "| t (s) | event | host | its roles | Ray node ended | restarted | recovered in (s) |",
             "|---|---|---|---|---|---|---|"]
    for e in result["events"]:
        lines.append(f"| {e.get('t', '-')} | {e['kind']} | {e.get('host', '-')} | "
                     f"{', '.join(e.get('roles_on_host', [])) or '-'} | "
                     f"{e.get('node_lost', 'killed' if e['kind'].startswith('kill') else '-')} | "
                     f"{', '.join(e.get('restarted', [])) or '-'} | {e.get('recovered_s', e.get('skipped', '-'))} |")
    if "checks" in result:
        ins = result["inserts"]
        lines += ["", "Accounts (summary.json): " + ", ".join(f"{k} {v}" for k, v in ins.items() if k != "per_writer"),
                  "", "| writer | " + " | ".join(k for k in next(iter(ins["per_writer"].values()))) + " |",
                  "|---" * (1 + len(next(iter(ins["per_writer"].values())))) + "|"]
        lines += [f"| {w} | " + " | ".join(str(v) for v in row.values()) + " |" for w, row in ins["per_writer"].items()]
        lines += ["",
                  f"Replay inserts {result['replay_inserts']} of {result['total_inserts']}, gradient steps "
                  f"{result['grad_steps']} of {result['target_grad_steps']}, env steps {result['env_steps']}; "
                  f"role starts {result['role_starts']}.", "", "| check | holds |", "|---|---|"]
        lines += [f"| {k} | {v} |" for k, v in result["checks"].items()]
    if result.get("failure"):
        lines += ["", "```", result["failure"][-4000:], "```"]
    (out / "README.md").write_text("\n".join(lines) + "\n")


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--duration", type=float, default=600.0, help="seconds of chaos (when --events is not given)")
    ap.add_argument("--events", help="a fixed comma-separated list of event kinds instead of random ones "
                    f"({', '.join(KINDS)})")
    ap.add_argument("--config", default=PRESET)
    ap.add_argument("--total", type=int, default=81920, help="the run's env steps")
    ap.add_argument("--actors", type=int, default=2)
    ap.add_argument("--services-hosts", type=int, default=2)
    ap.add_argument("--actor-hosts", type=int, default=2)
    ap.add_argument("--head-actors", action="store_true", help="the head offers decadqn_actors too")
    ap.add_argument("--lead", type=int, default=32, help="sequences the actors may claim past what they hold")
    ap.add_argument("--checkpoint-s", type=float, default=15.0)
    ap.add_argument("--partition-s", type=float, default=45.0)
    ap.add_argument("--blip-s", type=float, default=8.0)
    ap.add_argument("--slow-s", type=float, default=30.0)
    ap.add_argument("--slow-rate", default="1mbit")
    ap.add_argument("--gap-s", type=float, nargs=2, default=(10.0, 40.0))
    ap.add_argument("--recover-s", type=float, default=900.0)
    ap.add_argument("--finish-s", type=float, default=1200.0)
    ap.add_argument("--work", help="working directory (default /tmp/dqc<pid>; removed unless --keep). Keep it "
                    "short: Ray's unix sockets go under it, and their paths may not exceed 107 bytes")
    ap.add_argument("--keep", action="store_true")
    ap.add_argument("--out", help="a directory for result.json and README.md")
    args = ap.parse_args(argv)
    if os.geteuid() != 0:
        print("needs root (ip netns, tc)", file=sys.stderr)
        return 2
    for kind in (args.events.split(",") if args.events else []):
        if kind not in KINDS:
            ap.error(f"--events: unknown kind {kind!r} (one of {', '.join(KINDS)})")
    result = Chaos(args).main()
    print(json.dumps({k: v for k, v in result.items() if k != "timeline"}, indent=1))
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "result.json").write_text(json.dumps(result, indent=1) + "\n")
        write_readme(result, out, argv)
    return 0 if result.get("ok") else 1


if __name__ == "__main__":
    sys.exit(main())
