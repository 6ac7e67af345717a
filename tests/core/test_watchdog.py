"""The stall watchdog (decadqn_core/watchdog.py): a loop that stops beating is reported with every
thread's stack and ends its process within the limit; one that beats is left alone."""
import os
from pathlib import Path
import subprocess
import sys
import textwrap
import time

import pytest

from decadqn_core import config as C
from decadqn_core.watchdog import EXIT_STALLED, Watchdog

REPO = Path(__file__).resolve().parents[2]


def test_a_loop_that_stops_beating_is_reported_with_its_stacks(tmp_path):
    seen = []
    wd = Watchdog(0.3, "unit", reports=[tmp_path / "stall.txt"], on_stall=seen.append, exit=False, poll_s=0.02)
    with wd:
        for _ in range(20):  # 0.6 s of beats: twice the limit, no report
            wd.beat("working")
            time.sleep(0.03)
        assert wd.stalled is None
        wd.beat("the last step before the stall")
        t0 = time.monotonic()
        while wd.stalled is None and time.monotonic() - t0 < 10:
            time.sleep(0.02)
    assert wd.stalled is not None, "the watchdog never fired"
    assert 0.3 <= time.monotonic() - t0 < 2.0
    assert seen == [wd.stalled] and "the last step before the stall" in wd.stalled
    report = (tmp_path / "stall.txt").read_text()
    assert report.startswith("decadqn watchdog: unit made no progress")
    assert "test_a_loop_that_stops_beating_is_reported_with_its_stacks" in report  # this thread's frame


def test_zero_disables_it_and_a_negative_limit_is_refused():
    wd = Watchdog(0, "off", exit=False).start()
    assert wd._thread is None
    wd.stop()
    with pytest.raises(C.ConfigError, match="train.watchdog_s"):
        C.load(REPO / "configs" / "smoke" / "matrix_climb.yaml", ["train.watchdog_s=-1"])


PLANTED = textwrap.dedent("""
    import sys, threading, time
    from decadqn_core import config as C
    from decadqn_core.curves import RunDir
    from decadqn_core.fused import FusedTrainer
    cfg = C.load(sys.argv[1], ["train.total_timesteps=4096", "train.log_interval=512", "train.test_interval=0",
                               "train.watchdog_s=" + sys.argv[3], "run.progress_bar=false",
                               "run.run_dir=" + sys.argv[2]])
    trainer = FusedTrainer(C.replace(cfg, train={"watchdog_s": 0}))
    trainer.train(None)  # compiles every program, so that the watched run below starts at once
    trainer.cfg = cfg  # the same run, now with the watchdog's limit
    run = RunDir.create(cfg, "fused")
    print("RUN", run.path, flush=True)
    chunks = []
    def stall_in_the_second_chunk(state):
        chunks.append(1)
        if len(chunks) == 2:
            print("STALL", time.time(), flush=True)
            threading.Event().wait()  # blocks in a lock, as a wedged XLA call does
    def on_stall(report):
        print("ON_STALL", report.splitlines()[0][:60], flush=True)
    trainer.train(run, on_chunk=stall_in_the_second_chunk, on_stall=on_stall)
    print("FINISHED", flush=True)
""")


@pytest.mark.subprocess  # a fused training program in a process the watchdog ends
def test_a_planted_stall_fails_a_fused_run_with_its_stacks_within_the_limit(tmp_path):
    limit = 4.0  # the programs are compiled before the watched run starts
    script = tmp_path / "planted.py"
    script.write_text(PLANTED)
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=str(REPO))
    proc = subprocess.run([sys.executable, str(script), str(REPO / "configs" / "smoke" / "matrix_climb.yaml"),
                           str(tmp_path / "runs"), str(limit)], capture_output=True, text=True, env=env,
                          timeout=300, cwd=REPO)
    ended = time.time()
    out = proc.stdout
    assert proc.returncode == EXIT_STALLED, f"exit {proc.returncode}\nstdout:\n{out}\nstderr:\n{proc.stderr[-3000:]}"
    assert "FINISHED" not in out and "ON_STALL decadqn watchdog" in out, out
    stall_at = float(next(line for line in out.splitlines() if line.startswith("STALL")).split()[1])
    assert limit <= ended - stall_at < limit + 10, ended - stall_at
    assert "made no progress" in proc.stderr and "stall_in_the_second_chunk" in proc.stderr, proc.stderr[-3000:]
    run_dir = Path(next(line for line in out.splitlines() if line.startswith("RUN")).split()[1])
    report = (run_dir / "stall.txt").read_text()
    assert "last: chunk " in report and "stall_in_the_second_chunk" in report, report[:2000]
