"""`ray start` allows a raylet a fixed 30 s to register; on a loaded machine it can take
longer and `ray start` exits 1 ("timed out during startup"). The netns tool starts such a host
again, a bounded number of times, and treats every other exit as the error it is. No
namespaces or Ray here: the tool's start-and-wait logic over a stand-in `ray` that follows
a plan (time out, fail, or run)."""
from __future__ import annotations

import os
from pathlib import Path
import sys

import pytest
from svc_helpers import REPO

sys.path.insert(0, str(REPO / "deploy" / "netns"))
import netns_cluster as N  # noqa: E402

FAKE_RAY = """#!/bin/sh
# The host is the N of --temp-dir=.../rayN; its plan file's first line is what this start does.
for a in "$@"; do case "$a" in --temp-dir=*) host="${a##*ray}";; esac; done
plan="$PLANS/plan-$host"
step="$(head -n 1 "$plan")"; sed -i 1d "$plan"
case "$step" in
  timeout) echo "Exception: The current node timed out during startup. This could happen because ..."; exit 1;;
  client-timeout) echo "RuntimeError: Timed out waiting for node info for node_id=30abd16482."; exit 1;;
  fail) echo "ray start: something else went wrong"; exit 1;;
  *) touch "$PLANS/registered-$host-$$"; exec sleep 600;;
esac
"""


class OneMachine(N.NetnsCluster):
    """The tool's logic with processes of this machine standing in for hosts."""
    poll_s = 0.1

    def exec(self, i, args, **kw):
        return args

    def _kill_namespace(self, ns):
        p = self.procs.get(int(ns.rsplit("h", 1)[1]))
        if p is not None and p.poll() is None:
            p.kill()
            p.wait()

    def alive_nodes(self, python=sys.executable):
        # What the GCS would say: the hosts whose current start has registered and still runs.
        plans = Path(os.environ["PLANS"])
        return sorted(str(i) for i, p in self.procs.items()
                      if p.poll() is None and (plans / f"registered-{i}-{p.pid}").exists())


@pytest.fixture
def cluster(tmp_path, monkeypatch):
    ray = tmp_path / "ray"
    ray.write_text(FAKE_RAY)
    ray.chmod(0o755)
    monkeypatch.setenv("PLANS", str(tmp_path))
    c = OneMachine("dqslow", hosts=3, workdir=tmp_path / "w", subnet="10.99.0.0/24")
    c.workdir.mkdir()
    c.env, c._ray, c._object_store_bytes = dict(os.environ), str(ray), 1 << 20

    def plan(host: int, *steps: str) -> None:
        (tmp_path / f"plan-{host}").write_text("".join(s + "\n" for s in steps))
    yield c, plan
    for p in c.procs.values():
        if p.poll() is None:
            p.kill()
            p.wait()


def test_a_host_that_timed_out_registering_is_started_again(cluster, capsys):
    c, plan = cluster
    plan(0, "client-timeout", "run")  # the head's client server gave up on the node's info
    plan(1, "timeout", "timeout", "run")
    c.join(0)
    c.join(1)
    assert c.wait_nodes(c._ray, 2, 60) == ["0", "1"]
    assert c._retries == {0: 1, 1: 2}
    err = capsys.readouterr().err
    assert "ray start on dqslow-h0 timed out registering" in err and "ray start on dqslow-h1" in err
    # Its log keeps both failed starts.
    assert Path(c.logs[1]).read_text().count("timed out during startup") == 2


def test_other_failures_and_too_many_timeouts_are_errors(cluster):
    c, plan = cluster
    plan(0, "run")
    plan(1, "fail")
    plan(2, *["timeout"] * (N.START_RETRIES + 1))
    c.join(0)
    c.join(1)
    with pytest.raises(RuntimeError, match="(?s)ray start on dqslow-h1 exited 1:.*something else went wrong"):
        c.wait_nodes(c._ray, 2, 60)
    assert c._retries == {}
    c.join(2)
    with pytest.raises(RuntimeError, match="ray start on dqslow-h1 exited 1"):
        c.wait_nodes(c._ray, 3, 60)  # h1 still failed
    del c.procs[1]
    with pytest.raises(RuntimeError, match="(?s)ray start on dqslow-h2 exited 1:.*timed out during startup"):
        c.wait_nodes(c._ray, 2, 60)
    assert c._retries == {2: N.START_RETRIES}


def test_a_host_killed_after_a_retried_start_is_not_started_again(cluster):
    """A host lost on purpose (the fault tests kill one) is not a slow start, though its log
    still holds the timeout of its first start."""
    c, plan = cluster
    plan(0, "run")
    plan(1, "timeout", "run", "run")
    c.join(0)
    c.join(1)
    assert c.wait_nodes(c._ray, 2, 60) == ["0", "1"]
    c.kill_host(1)
    with pytest.raises(RuntimeError, match="ray start on dqslow-h1 exited -9"):
        c.wait_nodes(c._ray, 2, 60)
    assert c._retries == {1: 1}
