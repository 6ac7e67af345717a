"""The replay's promise over a real network: a server host partitioned (packets dropped, not
reset, for longer than the keepalive), SIGKILLed while cut off, SIGKILLed while reachable and
slowed, while writers on another host stream to it. The short setting of
benchmarks/replay_chaos.py (the same code; its long setting's figures are in docs/replay.md):
every appended sequence is stored exactly once and uncorrupted, read back from the server's
final checkpoint; no writer fails or hangs."""
from __future__ import annotations

import json
import os
from pathlib import Path
import shutil
import subprocess
import sys

import pytest

REPO = Path(__file__).resolve().parents[2]


def _why_not() -> str | None:
    if os.geteuid() != 0:
        return "needs root for ip netns"
    if shutil.which("ip") is None or shutil.which("tc") is None:
        return "needs iproute2 (ip, tc)"
    return None


@pytest.mark.slow
@pytest.mark.subprocess
@pytest.mark.timeout(900)
def test_partitions_kills_and_a_slow_link_lose_nothing_acknowledged(tmp_path, report):
    why = _why_not()
    if why:
        pytest.skip(why)
    out = tmp_path / "chaos.json"
    # Two partitions of 35 s (keepalive 20 s + 10 s): the first with the server alive behind
    # it, the second with the server SIGKILLed half-way and restarted after the heal.
    cmd = [sys.executable, str(REPO / "benchmarks" / "replay_chaos.py"), "--sequences", "2000", "--kills", "2",
           "--partitions", "2", "--slow", "1", "--slow-s", "5", "--writers", "3", "--prefix", f"rq{os.getpid() % 997}",
           "--out", str(out)]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=840, cwd=REPO)
    assert out.exists(), f"exit {r.returncode}\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    res = json.loads(out.read_text())
    report(f"replay chaos (short): {res['appended']} appended, {res['stored']} stored, {res['kills']} kills, "
           f"{res['partitions']} partitions of {res['partition_s']:.0f} s, {res['reconnects']} reconnects, "
           f"{res['resent_requests']} requests resent, {res['wall_s']:.0f} s")
    assert res["partitions"] == 2 and res["partitions_with_kill"] == 1 and res["kills"] == 3, res
    assert res["slow_periods"] == 1
    assert res["writer_errors"] == [] and res["writers_done"] == 3, res
    assert res["appended"] >= 2000 and res["acknowledged"] == res["appended"], res
    assert res["stored"] == res["appended"] and res["lost"] == 0 and res["duplicates"] == 0, res
    assert res["corrupted"] == 0 and res["stored_never_appended"] == 0
    # The faults reached the writers: their streams broke and they reconnected.
    assert res["reconnects"] >= 3, res
    assert res["holds"] and r.returncode == 0
    # Nothing of the hosts is left.
    links = subprocess.run(["ip", "-o", "link"], capture_output=True, text=True).stdout
    spaces = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    prefix = f"rq{os.getpid() % 997}-"
    assert prefix not in links and prefix not in spaces
