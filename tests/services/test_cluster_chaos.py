"""The cluster chaos run, short (benchmarks/cluster_chaos.py; its 10-minute randomized form
is docs/results/cluster_chaos): three network-namespace hosts with Ray's token auth, a
cluster run under TLS submitted with `ray job submit`, held on a leash while the services
host is cut off (packets dropped for 35 s, longer than the gRPC keepalive's 30 s) and then a
host's link blips; the run then completes with exact accounts. test_multihost.py loses
hosts (the services host, an actor host) at chosen worst moments; this one cuts them off.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
from svc_helpers import REPO, SMALL, train_env

pytestmark = [pytest.mark.slow, pytest.mark.netns, pytest.mark.ray, pytest.mark.timeout(2400)]

EVENTS = "partition_services,blip"


@pytest.mark.subprocess
def test_a_cluster_run_rides_out_a_partition_and_a_blip_with_exact_accounts(tmp_path, report):
    if os.geteuid() != 0:
        pytest.skip("needs root for ip netns")
    out = tmp_path / "out"
    cmd = [sys.executable, str(REPO / "benchmarks" / "cluster_chaos.py"), "--events", EVENTS, "--head-actors",
           # One actor, on the head: a lost actor host is test_multihost's. Two services hosts, so
           # that the services come back on the other when Ray ends the cut-off node.
           "--actors", "1", "--actor-hosts", "0", "--services-hosts", "2", "--partition-s", "35",
           "--gap-s", "2", "3",
           "--config", SMALL, "--total", "19200",  # what is tested is the cluster's (svc_helpers)
           "--work", f"/tmp/dqct{os.getpid()}", "--out", str(out)]  # short: Ray's socket paths
    r = subprocess.run(cmd, cwd=REPO, env=train_env(tmp_path), capture_output=True, text=True, timeout=2300)
    said = r.stdout[-6000:] + r.stderr[-6000:]
    assert (out / "result.json").exists(), said
    result = json.loads((out / "result.json").read_text())
    for e in result["events"]:
        report(f"{e['kind']} on {e.get('host')} (roles {e.get('roles_on_host')}): node ended "
               f"{e.get('node_lost', '-')}, restarted {e.get('restarted')}, recovered in {e.get('recovered_s')} s")
    assert r.returncode == 0 and result["ok"], result.get("failure") or said
    ins = result["inserts"]
    report(f"accounts: acknowledged {ins['acknowledged']}, stored {ins['stored']}, stored_unheard "
           f"{ins['stored_unheard']}, lost {ins['lost']}, gaps {ins['gaps']}, resent {ins['resent_requests']}; "
           f"replay inserts {result['replay_inserts']} of {result['total_inserts']}, grad steps "
           f"{result['grad_steps']} of {result['target_grad_steps']}; role starts {result['role_starts']}")
    assert all(result["checks"].values()), result["checks"]
    partition, blip = result["events"]
    assert {"learner", "replay"} <= set(partition["roles_on_host"]), partition
    if partition["node_lost"]:  # Ray ended the cut-off node: its roles came back elsewhere
        assert {"learner", "replay"} <= set(partition["restarted"]), partition
    assert "skipped" not in blip, blip
    assert result["role_starts"]["learner"] >= 1 + partition["node_lost"]
    assert result["left_behind"] == [], result["left_behind"]
