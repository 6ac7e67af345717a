"""The stall watchdog (decadqn_core/watchdog.py): a loop that stops beating is reported with every
thread's stack and ends its process within the limit; one that beats is left alone."""
import os
from pathlib import Path
import signal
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


STOPS_ITSELF = textwrap.dedent("""
    import os, signal, sys, threading, time
    from decadqn_core.watchdog import Watchdog
    wd = Watchdog(float(sys.argv[1]), "stopped", poll_s=0.05).start()
    wd.beat("working")
    busy = time.thread_time()
    while time.thread_time() - busy < 0.3:  # mid-chunk: CPU work that goes on after the stop
        pass
    os.kill(os.getpid(), signal.SIGSTOP)  # held here until the test continues it
    while time.thread_time() - busy < 0.6:
        pass
    wd.beat("the hang")
    print("HANG", flush=True)
    time.sleep(float(sys.argv[1]) / 2)  # half the limit of the hang has passed
    os.kill(os.getpid(), signal.SIGSTOP)
    print("CONTINUED", time.time(), flush=True)
    threading.Event().wait()
""")


def _continue_when_stopped(proc, stop_s: float) -> None:
    """Waits until the child has stopped itself, keeps it stopped for stop_s, continues it."""
    deadline = time.monotonic() + 60
    while True:
        try:
            state = Path(f"/proc/{proc.pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except FileNotFoundError:
            state = "gone"
        if state == "T":
            break
        if proc.poll() is not None or time.monotonic() > deadline:
            out, err = proc.communicate(timeout=10) if proc.poll() is not None else ("", "")
            proc.kill()
            pytest.fail(f"the child ended or never stopped itself (state {state}, exit {proc.returncode})\n"
                        f"{out}\n{err[-3000:]}")
        time.sleep(0.02)
    time.sleep(stop_s)
    proc.send_signal(signal.SIGCONT)


@pytest.mark.subprocess  # a process stopped with SIGSTOP, as Ctrl-Z or a suspended Slurm job does
def test_a_stopped_process_is_not_a_stall_but_a_hang_after_it_still_is(tmp_path):
    limit, stop_s = 1.5, 3.0  # each stop lasts twice the limit
    script = tmp_path / "stops_itself.py"
    script.write_text(STOPS_ITSELF)
    proc = subprocess.Popen([sys.executable, str(script), str(limit)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=dict(os.environ, PYTHONPATH=str(REPO)), cwd=REPO)
    try:
        _continue_when_stopped(proc, stop_s)  # stopped mid-work: the time it was stopped is not the loop's
        _continue_when_stopped(proc, stop_s)  # stopped in a hang, half its limit in
        out, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    ended = time.time()
    assert proc.returncode == EXIT_STALLED, f"exit {proc.returncode}\nstdout:\n{out}\nstderr:\n{err[-3000:]}"
    assert "HANG" in out, f"killed by the first stop:\n{err[-3000:]}"
    assert err.count("did not run for 3 s") == 2, err[-3000:]
    # The hang's half limit before the second stop counts, the stop does not: it fires about
    # limit/2 after being continued, where counting the stop would have fired at once.
    continued = float(next(line for line in out.splitlines() if line.startswith("CONTINUED")).split()[1])
    assert limit / 4 <= ended - continued < limit + 10, ended - continued
    fired = next(line for line in err.splitlines() if "made no progress" in line)
    assert "last: the hang" in fired and float(fired.split("made no progress for ")[1].split()[0]) < stop_s, fired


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
