"""Cluster mode across three real hosts: network namespaces on a private bridge, each
running its own Ray node (`ray start --head` on one, `ray start --address` on two), Ray's
token authentication on, every link of the run under TLS.

One run, submitted with `ray job submit`: learner and replay on a host of their own (h1,
offering the `decadqn_services` resource), the actors on the head (h0) and h2 (offering
`decadqn_actors`). While the run is held, the test checks what the cluster's network can
reach (the run's token and CA are needed: a client with another run's token is refused,
one without the CA cannot connect). Then, with the run going (actors inserting, the learner
sampling), it loses the services host with inserts acknowledged since replay's last
checkpoint (every process in its namespace killed; a replacement host h3 joins), and then
an actor host. The run finishes: learner and replay come back on h3 from their checkpoints
in the run directory (a path every host shares), the writers resend what the lost replay
had not checkpointed, the lost actor's unstored claims are run again, and the summary
shows every acknowledged sequence stored (lost 0), the run's exact inserts and updates.

Needs root (ip netns); the namespaces, veths and bridge are removed however the test ends.
"""
from __future__ import annotations

import json
import os
from pathlib import Path
import re
import shutil
import subprocess
import sys
import time

import pytest
from svc_helpers import REPO, SMALL, read_rows, run_dirs, train_env
from tls_certs import make_ca_and_server

from decadqn_core import config as C
from services import run_config as RC

sys.path.insert(0, str(REPO / "deploy" / "netns"))
import cluster_probe  # noqa: E402
from netns_cluster import NetnsCluster, remove_stale_clusters  # noqa: E402

pytestmark = [pytest.mark.slow, pytest.mark.netns, pytest.mark.ray, pytest.mark.timeout(2400)]

BIN = Path(sys.executable).parent
RAY, PYTHON = str(BIN / "ray"), sys.executable
# Limits for what will happen: each wait returns as soon as it has; a loaded 2-core machine
# running three Ray nodes may take many times longer than an idle one.
CLUSTER_UP_S, CLI_S, HELD_S, RESCHEDULE_S, FINISH_S = 300, 180, 900, 600, 900
TOTAL, HOLD = 12288, 3840  # env steps: 48 rollouts of 16 envs x 16 steps, held after 15
SEQ_PER_ROLLOUT = 16
LEAD = 2 * SEQ_PER_ROLLOUT  # one rollout of each actor in flight at a time while the test watches
REPLAY_CKPT_S = 20
# h0: head, actors; h1: learner and replay; h2: actors; h3: joins when h1 is lost.
CPUS = [1, 1, 1, 1]
RESOURCES = [{"decadqn_actors": 1}, {"decadqn_services": 1}, {"decadqn_actors": 1}, {"decadqn_services": 1}]


def _can_make_namespaces() -> str | None:
    if os.geteuid() != 0:
        return "needs root for ip netns"
    if shutil.which("ip") is None:
        return "needs the ip command (iproute2)"
    return None


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    why = _can_make_namespaces()
    if why:
        pytest.skip(why)
    work = tmp_path_factory.mktemp("multihost")
    remove_stale_clusters()  # of test sessions killed before their teardown ran
    prefix = f"dq{os.getpid()}"
    c = NetnsCluster(prefix, 4, workdir=f"/tmp/{prefix}")  # short: Ray puts unix sockets under it
    env = train_env(work)
    env["PATH"] = f"{BIN}{os.pathsep}{env.get('PATH', '')}"  # `decadqn` for the job's entrypoint
    try:
        c.create()
        certs = make_ca_and_server(work / "tls", c.addresses)
        c.start_ray(env, RAY, cpus=CPUS, resources=RESOURCES, hosts=3)
        c.wait_nodes(RAY, 3, CLUSTER_UP_S)
        yield {"cluster": c, "certs": certs, "env": c.env}
    finally:
        c.destroy()
        assert not c.leftovers(), f"left behind: {c.leftovers()}"


def _on(c: NetnsCluster, host: int, args: list[str], timeout: float = CLI_S, **kw) -> subprocess.CompletedProcess:
    return c.run(host, args, timeout=timeout, env={**c.env, "PYTHONPATH": str(REPO)}, cwd=REPO, **kw)


def Probe(c: NetnsCluster, host: int, log: Path) -> cluster_probe.Probe:
    return cluster_probe.Probe(c, host, log, env={**c.env, "PYTHONPATH": str(REPO)}, cwd=REPO, python=PYTHON)


def _check_held_run(c, certs, run: Path, namespace: str, head_probe: Probe, other_probe: Probe, job_logs) -> None:
    reg = head_probe("registry", c.gcs, namespace)
    token = (run / "token").read_text().strip()
    # Quiescent: every claimed rollout inserted and acknowledged, so none is in flight.
    _wait(lambda: head_probe("connect", reg["replay"], "replay", token, certs["ca"]).get("inserts")
          == head_probe("registry", c.gcs, namespace)["claimed"] == HOLD // 16, 300,
          "replay to hold every claimed sequence", job_logs)

    # Placement: learner and replay on h1 (services resource), the actors on h0 and h2.
    head, services, actors = c.addresses[:3]
    assert reg["replay"].startswith(services + ":") and reg["params"].startswith(services + ":"), reg
    nodes = {a: _node_of(run / "logs" / f"{a}.log", a, 1) for a in ("actor0", "actor1")}
    assert set(nodes.values()) == {head, actors}, nodes

    # Security, from another host of the cluster: what a second run's driver could try.
    for address, service in ((reg["replay"], "replay"), (reg["params"], "params")):
        assert other_probe("connect", address, service, token, certs["ca"])["status"] == "OK"
        assert other_probe("connect", address, service, "another-runs-token", certs["ca"])["status"] \
            == "UNAUTHENTICATED"
        assert other_probe("connect", address, service, "-", certs["ca"])["status"] == "UNAUTHENTICATED"
        assert other_probe("connect", address, service, token, "-")["status"] == "UNAVAILABLE"  # no CA, no TLS


def _logs(runs: Path) -> str:
    """The last lines of every role's log, then each log's last line of its own (what a
    reader of only the end of a CI log should see: where each role stopped)."""
    out, last = [], []
    for run in run_dirs(runs) if runs.exists() else []:
        for p in sorted((run / "logs").glob("*.log")):
            lines = p.read_text(errors="replace").splitlines()
            out.append(f"--- {p.name} ---\n" + "\n".join(lines[-15:]))
            said = [line for line in lines if "is unavailable" not in line]  # the driver's polls of a restart
            last.append(f"last of {p.name}: {said[-1][:300] if said else '(empty)'}")
    return "\n".join(out + ["--- where each role stopped ---"] + last)


def _wait(predicate, timeout: float, what: str, show):
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout:g}s waiting for {what}\n{show()}\n(timed out waiting for {what})")
        time.sleep(2)


def _node_of(log: Path, role: str, start: int) -> str | None:
    if not log.exists():
        return None
    m = re.search(rf"{role} start {start} on node (\S+)", log.read_text(errors="replace"))
    return m[1] if m else None


DOCS = REPO / "docs" / "distributed.md"
DOCS_S = 1500  # the whole sequence: a 3-host cluster, a short cluster run, its report, teardown


def docs_sequence() -> list[str]:
    """The commands of docs/distributed.md's namespace sequence, as written (a command's
    continuation lines joined)."""
    text = DOCS.read_text()
    found = re.search(r"<!-- netns-sequence -->\s*```bash\n(.*?)```\s*<!-- /netns-sequence -->", text, re.S)
    assert found, f"{DOCS}: no ```bash block between <!-- netns-sequence --> markers"
    commands, current = [], ""
    for line in found[1].splitlines():
        current += line[:-1] + " " if line.endswith("\\") else line
        if not line.endswith("\\"):
            if current.strip():
                commands.append(current.strip())
            current = ""
    return commands


def test_the_docs_namespace_sequence_runs_as_written(tmp_path, report):
    """docs/distributed.md's copy-paste sequence, run by bash from the repository as a
    newcomer's root shell would (no Ray or service variables of this session), with RUNS in
    this test's directory and the tool's state file beside it: every step must succeed, the
    run must complete across the hosts, and `down` must leave nothing."""
    why = _can_make_namespaces()
    if why:
        pytest.skip(why)
    if not (REPO / ".venv" / "bin" / "activate").exists():
        pytest.skip(f"the docs activate {REPO}/.venv, which this checkout does not have (run `make`)")
    listed = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    assert not re.search(r"^dq-h\d", listed, re.M), \
        f"a cluster of prefix dq is up already ({listed.split()}): `python deploy/netns/netns_cluster.py down` first"
    commands = docs_sequence()
    assert any("netns_cluster.py up" in c for c in commands) and "netns_cluster.py down" in commands[-1], commands
    runs, out = tmp_path / "runs", tmp_path / "sequence.log"
    script = ["set -e"]
    for i, command in enumerate(commands):
        script += [f"echo \"@@step {i} $(date +%s.%N)\"", command]
    script.append('echo "@@end $(date +%s.%N)"')
    keep = {k: v for k, v in os.environ.items()
            if not k.startswith(("RAY_", "DECADQN_TOKEN", "VIRTUAL_ENV")) and k != "PYTHONPATH"}
    env = {**keep, "RUNS": str(runs), "DECADQN_NETNS_STATE": str(tmp_path / "netns-state.json"),
           "PATH": os.environ["PATH"].replace(f"{BIN}{os.pathsep}", "")}
    try:
        with out.open("w") as log:
            r = subprocess.run(["bash", "-c", "\n".join(script)], cwd=REPO, env=env, stdout=log,
                               stderr=subprocess.STDOUT, text=True, timeout=DOCS_S)
    finally:
        if (tmp_path / "netns-state.json").exists():  # a step failed before `down`: take the hosts down
            subprocess.run([PYTHON, str(REPO / "deploy" / "netns" / "netns_cluster.py"), "down"],
                           env=env, cwd=REPO, capture_output=True, timeout=300)
    text = out.read_text()
    marks = [(line.split()[1], float(line.split()[-1])) for line in text.splitlines() if line.startswith("@@")]
    times = [(commands[int(a)].split("#")[0].strip()[:70], b_t - a_t)
             for (a, a_t), (_, b_t) in zip(marks, marks[1:]) if a != "end"]
    for what, seconds in times:
        report(f"{seconds:6.1f} s  {what}")
    assert r.returncode == 0, f"the docs' sequence failed (exit {r.returncode}); its output:\n{text[-6000:]}"
    assert len(times) == len(commands), f"not every step ran:\n{text[-3000:]}"
    run = run_dirs(runs / "netns")
    assert len(run) == 1, f"one run expected in {runs / 'netns'}, found {run}"
    summary = json.loads((run[0] / "summary.json").read_text())
    nodes = {n for starts in summary["role_nodes"].values() for n in starts}
    report(f"summary: completed {summary['completed']}, env_steps {summary['env_steps']}, "
           f"grad_steps {summary['grad_steps']}, role_nodes {summary['role_nodes']}, inserts {summary['inserts']}")
    assert summary["completed"] and summary["failure"] is None, summary
    total = int(re.search(r"train\.total_timesteps=(\d+)", " ".join(commands)).group(1))
    assert summary["env_steps"] == total and summary["grad_steps"] > 0, summary
    assert summary["role_nodes"]["learner"] == summary["role_nodes"]["replay"], summary["role_nodes"]
    assert len(nodes) >= 2, f"the run stayed on one host: {summary['role_nodes']}"
    ins = summary["inserts"]
    assert ins["lost"] == 0 and ins["acknowledged"] + ins["stored_unheard"] == ins["stored"], ins
    assert (runs / "netns" / "report" / "results.md").exists(), text[-3000:]
    assert "nothing left behind" in text, text[-2000:]
    listed = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    assert not re.search(r"^dq-h\d", listed, re.M), f"namespaces left: {listed}"


def test_job_submit_without_the_ray_token_is_refused(cluster):
    """The token is what stands between the cluster and anyone who can reach its port."""
    c = cluster["cluster"]
    env = {k: v for k, v in c.env.items() if not k.startswith("RAY_AUTH_TOKEN")}
    r = c.run(1, [RAY, "job", "list", "--address", c.dashboard], timeout=CLI_S,
              env={**env, "RAY_AUTH_TOKEN": "not-the-token"})
    said = r.stdout + r.stderr
    # Refused by the head: its dashboard answers 403 "Forbidden: Invalid authentication token",
    # which Ray's job SDK raises as this AuthenticationError (a client-side failure, e.g. no
    # token found, reads differently).
    assert r.returncode == 1, said[-2000:]
    assert "AuthenticationError: Authentication failed: Forbidden: Invalid authentication token" in said, said[-2000:]


@pytest.mark.subprocess  # `decadqn train --mode cluster` on a host
def test_cluster_mode_beyond_loopback_refuses_plaintext(cluster, tmp_path):
    """Before TLS settings existed, the run's token and trajectories crossed the bridge in clear."""
    c = cluster["cluster"]
    r = c.run(0, [str(BIN / "decadqn"), "train", "--mode", "cluster", "--config", SMALL, "--no-progress",
                  "--set", f"run.run_dir={tmp_path / 'runs'}"], timeout=CLI_S, cwd=REPO,
              env={**c.env, "RAY_ADDRESS": c.gcs})
    assert r.returncode == 2, r.stdout[-2000:] + r.stderr[-2000:]
    assert "without TLS" in r.stderr and "services.plaintext" in r.stderr, r.stderr[-2000:]


@pytest.mark.subprocess  # a cluster-mode training run
def test_a_run_survives_losing_its_services_host_and_an_actor_host_with_inserts_in_flight(cluster, tmp_path, report):
    c, certs = cluster["cluster"], cluster["certs"]
    runs = tmp_path / "runs"
    # Dec-Tiger (SMALL): the cluster is what is tested, and its roles restart in seconds. Its
    # rollouts as cramped_room's, 16 envs x 16 steps, for the counts above.
    sets = [f"train.total_timesteps={TOTAL}", "train.num_steps=16", "train.test_interval=0", f"run.run_dir={runs}",
            f"services.tls_cert={certs['cert']}", f"services.tls_key={certs['key']}",
            f"services.tls_ca={certs['ca']}", "services.placement.strategy=SPREAD",
            "services.placement.learner_with_replay=true", "services.placement.services_resource=decadqn_services",
            "services.placement.actors_resource=decadqn_actors",
            # Learner checkpoints often (what it redoes after the loss is short); replay's every
            # 20 s, and the loss comes within 10 s of one, with inserts acknowledged since.
            "services.learner_checkpoint_interval_s=5", f"services.replay_checkpoint_interval_s={REPLAY_CKPT_S}",
            "services.reconnect_timeout_s=600"]
    submit = [RAY, "job", "submit", "--address", c.dashboard, "--working-dir", ".", "--no-wait", "--",
              "decadqn", "train", "--mode", "cluster", "--config", SMALL, "--no-progress",
              "--hold-at-env-steps", str(HOLD), *[a for s in sets for a in ("--set", s)]]
    r = _on(c, 0, submit)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    job = re.search(r"raysubmit_\w+", r.stdout + r.stderr)[0]

    def job_logs() -> str:
        out = _on(c, 0, [RAY, "job", "logs", "--address", c.dashboard, job])
        return ("\n".join((out.stdout + out.stderr).splitlines()[-40:]) + "\n" + _logs(runs)
                + f"\njob {job}: {job_status()}")

    def job_status() -> str:
        out = _on(c, 0, [RAY, "job", "status", "--address", c.dashboard, job])
        return cluster_probe.job_status(out.stdout + out.stderr)

    def run_dir() -> Path | None:
        found = run_dirs(runs) if runs.exists() else []
        return found[0] if found else None

    polls = {"n": 0}

    def job_ended() -> bool:
        # The driver's log says how the run goes; `ray job status` (a CLI process on a loaded
        # machine) is asked only every 15th poll, to notice a job that died without a word.
        polls["n"] += 1
        return polls["n"] % 15 == 0 and job_status() in ("FAILED", "STOPPED", "SUCCEEDED")

    def driver_log() -> str:
        rd = run_dir()
        log = rd / "logs" / "driver.log" if rd is not None else None
        return log.read_text(errors="replace") if log is not None and log.exists() else ""

    def held() -> bool:
        if job_ended():
            pytest.fail(f"the job ended before it was held:\n{job_logs()}")
        return "held at" in driver_log()

    _wait(held, HELD_S, f"the run to be held at {HOLD} env steps", job_logs)
    run = run_dir()
    namespace = f"decadqn-{run.name}"
    head_probe, other_probe = Probe(c, 0, tmp_path / "probe0.log"), Probe(c, 2, tmp_path / "probe2.log")
    try:
        _check_held_run(c, certs, run, namespace, head_probe, other_probe, job_logs)
    finally:
        other_probe.close()  # host 2 is lost below
    nodes = {a: _node_of(run / "logs" / f"{a}.log", a, 1) for a in ("actor0", "actor1")}
    head, services, actors, spare = c.addresses
    # The registry stays with the driver: on a host that is lost below, every role's claims
    # and lookups would wait for Ray to restart it.
    assert re.search(rf"registry on node {re.escape(head)}\b", driver_log()), driver_log()[-3000:]
    token = (run / "token").read_text().strip()

    def replay() -> dict | None:
        """Replay's counters now, through the registry (None while it is away)."""
        reg = head_probe.ask("registry", c.gcs, namespace)
        if "error" in reg or not reg.get("replay"):
            return None
        info = head_probe.ask("connect", reg["replay"], "replay", token, certs["ca"])
        return info if info.get("status") == "OK" else None

    held_at = replay()
    # The run is on a leash from here to the last loss: each poll of a wait that needs the run
    # to move lets the actors claim LEAD sequences past what they hold, never the budget's
    # last two rollouts. Released outright, a fast machine finished the whole run in the
    # seconds the test spent waiting for the first restart, and nothing was left to observe.
    budget = TOTAL // 16 - 2 * SEQ_PER_ROLLOUT  # in sequences of 16 env steps, as the registry counts

    def leash() -> None:
        claimed = head_probe("registry", c.gcs, namespace)["claimed"]
        if claimed >= budget:
            pytest.fail(f"the run claimed {claimed} sequences, its budget before the test's last check: raise "
                        f"TOTAL\n{job_logs()}")
        head_probe("hold", c.gcs, namespace, str(min(claimed + LEAD, budget)))

    leash()

    # (a) The services host, while the actors insert and the learner samples, with sequences
    # acknowledged since replay's last checkpoint: a replay that restarts from it lacks them.
    def going_with_undurable() -> dict | None:
        leash()
        info = replay()
        if job_ended():
            pytest.fail(f"the job ended before the services host was lost:\n{job_logs()}")
        # A checkpoint holds part of the run, more was acknowledged since, and the next
        # checkpoint is at least 10 s away: the loss, a second from now, meets both.
        return info if (info and info["samples"] > held_at["samples"] and info["inserts"] > held_at["inserts"]
                        and info["durable_inserts"] > 0
                        and info["inserts"] - info["durable_inserts"] >= SEQ_PER_ROLLOUT
                        and time.time() - info["last_checkpoint_unix"] < REPLAY_CKPT_S - 10) else None

    at_loss = _wait(going_with_undurable, RESCHEDULE_S, "inserts acknowledged since replay's last checkpoint",
                    job_logs)
    c.kill_host(1)
    undurable = at_loss["inserts"] - at_loss["durable_inserts"]
    report(f"killed {c.ns(1)} ({services}: learner, replay) with {undurable} sequences acknowledged and in no "
           f"checkpoint (replay: {at_loss['inserts']} inserts, {at_loss['samples']} samples)")
    c.join(3, CPUS[3], RESOURCES[3])  # the replacement host
    for role in ("learner", "replay"):
        _wait(lambda role=role: _node_of(run / "logs" / f"{role}.log", role, 2), RESCHEDULE_S,
              f"{role} to be restarted on the replacement host", job_logs)
        assert _node_of(run / "logs" / f"{role}.log", role, 2) == spare

    # (b) An actor host, once every actor's writer has met the restored replay and it holds
    # their resends (each writer's floor has reached the last number it resent, from its log
    # line), and it takes new inserts: losing a writer while it still holds acknowledged
    # inserts that no replay has is the one case counted as lost (docs/replay.md), not the
    # one this test is about.
    def writers_met() -> dict[str, int] | None:
        """writer id -> last number it resent (0: none) for every actor's writer, or None
        while one has not met the new replay yet."""
        found = {}
        for actor in ("actor0", "actor1"):
            text = (run / "logs" / f"{actor}.log").read_text(errors="replace")
            writer = re.findall(r"acting: incarnation 1, .* writer (\S+)", text)
            met = dict(re.findall(r"replay writer (\S+): a new replay server; resending \d+ acknowledged "
                                  r"requests(?: \(numbers \d+\.\.(\d+)\))?", text))
            if not writer or writer[0] not in met:
                return None
            found[writer[0]] = int(met[writer[0]] or 0)
        return found

    def recovered() -> dict | None:
        leash()
        info = replay()
        met = writers_met()
        if not (info and met is not None and info["server_id"] != at_loss["server_id"]
                and info["inserts"] >= at_loss["inserts"] + SEQ_PER_ROLLOUT):
            return None
        reg = head_probe.ask("registry", c.gcs, namespace)
        for writer, last in met.items():
            w = head_probe.ask("writer", reg["replay"], token, certs["ca"], writer)
            if w.get("status") != "OK" or w["floor"] < last:
                return None
        return info

    before_actor_loss = _wait(recovered, RESCHEDULE_S, "the restored replay to hold every resend and take new "
                              "inserts", job_logs)
    lost_actor = next(a for a, n in nodes.items() if n == actors)
    c.kill_host(2)
    report(f"killed {c.ns(2)} ({actors}: {lost_actor}) while inserting (replay: {before_actor_loss['inserts']} "
           f"inserts)")
    def restarted() -> str | None:
        if job_ended():
            pytest.fail(f"the job ended before {lost_actor} was restarted:\n{job_logs()}")
        return _node_of(run / "logs" / f"{lost_actor}.log", lost_actor, 2)

    _wait(restarted, RESCHEDULE_S, f"{lost_actor} to be restarted on the head", job_logs)
    assert _node_of(run / "logs" / f"{lost_actor}.log", lost_actor, 2) == head
    _wait(lambda: head_probe.ask("release", c.gcs, namespace).get("released"), CLI_S, "the hold's release", job_logs)
    head_probe.close()
    _wait(lambda: "summary written" in driver_log() or job_ended(), FINISH_S, "the run's summary", job_logs)
    _wait(lambda: job_status() in ("SUCCEEDED", "FAILED", "STOPPED"), CLI_S, "the job to finish", job_logs)
    assert job_status() == "SUCCEEDED", job_logs()

    summary = json.loads((run / "summary.json").read_text())
    cfg = C.load(run / "config.yaml")
    ins = summary["inserts"]
    given_back = re.search(r"gave back (\d+) sequences", (run / "logs" / f"{lost_actor}.log").read_text())
    report(f"summary: acknowledged {ins['acknowledged']}, stored {ins['stored']}, lost {ins['lost']}, "
           f"resent {ins['resent_requests']} requests, gaps {ins['gaps']}, writers {ins['writers']}; "
           f"{lost_actor} gave back {given_back[1] if given_back else 0} claimed sequences; replay inserts "
           f"{summary['replay']['inserts']} of {RC.total_inserts(cfg)}, grad_steps {summary['grad_steps']} of "
           f"{RC.target_grad_steps(cfg)}, role_starts {summary['role_starts']}")
    assert summary["completed"] and summary["failure"] is None, summary
    # The actor host may die between an ack and the driver's next poll (1 s): what it stored
    # then is counted apart (stored_unheard), never as lost; every count exact.
    assert ins["lost"] == 0 and ins["acknowledged"] + ins["stored_unheard"] == ins["stored"] and ins["gaps"] == 0, ins
    assert ins["resent_requests"] >= 1, ins  # the writers did resend what the lost replay had not checkpointed
    assert summary["env_steps"] == TOTAL
    assert summary["replay"]["inserts"] == RC.total_inserts(cfg) == TOTAL // SEQ_PER_ROLLOUT, summary["replay"]
    assert summary["grad_steps"] == RC.target_grad_steps(cfg)
    starts = summary["role_starts"]
    kept_actor = "actor0" if lost_actor == "actor1" else "actor1"
    assert (starts["learner"], starts["replay"], starts[lost_actor], starts[kept_actor]) == (2, 2, 2, 1), starts
    assert summary["role_nodes"]["learner"] == [services, spare]
    assert summary["role_nodes"][lost_actor] == [actors, head]
    assert read_rows(run, "train")
