"""`decadqn sweep SWEEP.yaml`: algorithms × environments × seeds, fanned out over Ray.

    decadqn sweep configs/sweeps/ci.yaml [--out DIR] [--concurrency N] [--dry-run]
    ray job submit --working-dir . -- \
        python -m services.cli sweep configs/sweeps/paper_smax.yaml --out /shared/sweeps/smax

Each run is one Ray task with the sweep's resource request (num_cpus, num_gpus), writing
into a directory fixed by its coordinates, SWEEP_DIR/<environment>/<algorithm>/seed<k>/,
so a rerun of the same sweep finds it: a run with a summary.json and the same config is
skipped. A run that fails is recorded (state failed, the end of its error) and the others
go on; SWEEP_DIR/sweep_summary.json lists every run's state and is rewritten as runs end.
The exit status is 0 when every run finished, 1 when some failed, 2 for a bad sweep file.

SIGTERM (`kill`, `ray job stop`, a scheduler's preemption) or Ctrl-C stops the sweep: no run
is started after it, each run in flight is asked to stop as its own SIGTERM would ask it (a
fused run after its chunk, saving its resume state; a local or cluster run checkpointing its
roles), the summary records them `interrupted`, and the driver exits 143 (130 after Ctrl-C).
A second signal, or a run that has not stopped within STOP_GRACE_S, ends them at once. The
same command again carries each interrupted run on from where it stopped.

With `pack_seeds: K` (or --pack-seeds K) a fused sweep trains up to K consecutive seeds of
one environment and algorithm as one task, vmapped in one program (train.num_seeds); each
seed still gets its own directory, files and entry, as if it had run alone.

Inside a Ray job the tasks go to the job's cluster; elsewhere `--address` (or RAY_ADDRESS)
names one, and without either a local Ray instance is started.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
from pathlib import Path
import re
import signal
import sys
import time
import traceback
from typing import Any

import yaml

from decadqn_core import config as C
from decadqn_files.atomic import write_atomic
from decadqn_files.private import compile_cache_min_secs, resolve_compile_cache
from services.launch.stop_signals import StopSignalHandler

MODES = ("fused", "local", "cluster")
SUMMARY = "sweep_summary.json"
ERROR_FILE = "error.txt"
ERROR_TAIL = 4000  # characters of a failed run's error kept in the summary
# How long a signalled sweep waits for its runs in flight to save themselves before it ends
# them: under `ray job stop`'s grace (deploy/ray/runtime_env.yaml gives 600 s).
STOP_GRACE_S = 300.0
INTERRUPTED_RC = 130  # `decadqn train` stopped by a signal, its state saved
# A blocked ray.wait would hold a signal's handler until a run ends: the loop wakes this often.
WAIT_TICK_S = 1.0


@dataclasses.dataclass(frozen=True)
class EnvEntry:
    # A preset name (cramped_room, smax/3m, smoke/matrix_climb) or a YAML path.
    config: str
    overrides: dict = dataclasses.field(default_factory=dict)


@dataclasses.dataclass(frozen=True)
class Resources:
    num_cpus: float = 1.0
    num_gpus: float = 0.0


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    name: str
    algorithms: tuple[str, ...]
    seeds: tuple[int, ...]
    environments: dict
    # Applied to every run (dotted keys), then the environment's, then the algorithm's.
    overrides: dict = dataclasses.field(default_factory=dict)
    per_algorithm: dict = dataclasses.field(default_factory=dict)
    mode: str = "fused"
    # Runs in flight at once; 0: as many as the cluster's resources admit.
    concurrency: int = 0
    resources: Resources = Resources()
    # Ray retries of a run whose worker died (node lost, OOM kill); a run that raises is not retried.
    max_retries: int = 1
    # Directory of the sweep; relative paths are taken from the working directory.
    out: str = ""
    # XLA threads per CPU run (0: as many as num_cpus).
    jax_threads: int = 0
    # JAX persistent compilation cache shared by the roles and runs: "user" is this user's
    # private $XDG_CACHE_HOME/decadqn/jax (0700; the system temp directory is shared by every
    # user), "" disables, any other path is used as given.
    compile_cache: str = "user"
    # Fused sweeps: up to this many consecutive seeds of one environment and algorithm train
    # as one task, vmapped (train.num_seeds); 0 or 1: a task per run.
    pack_seeds: int = 0


@dataclasses.dataclass
class PlannedRun:
    key: str            # <environment>/<algorithm>/seed<k>
    environment: str
    algorithm: str
    seed: int
    path: Path
    config: dict        # the validated config as a mapping
    label: str          # the Prometheus `run` label


def _override_strings(mapping: dict, where: str) -> list[str]:
    if not isinstance(mapping, dict):
        raise C.ConfigError(f"{where}: expected a mapping of dotted keys to values, e.g. train.lr: 1.0e-3")
    return [f"{k}={json.dumps(v)}" for k, v in mapping.items()]


def load(path: str | Path, out: str | None = None) -> SweepConfig:
    path = Path(path)
    if not path.exists():
        raise C.ConfigError(f"sweep file {path} does not exist")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise C.ConfigError(f"{path}: not valid YAML: {exc}") from exc
    if not isinstance(data, dict):
        raise C.ConfigError(f"{path}: expected a mapping at the top level")
    for key in ("name", "algorithms", "seeds", "environments"):
        if key not in data:
            raise C.ConfigError(f"{path}: missing key {key}")
    sc = C.build_typed(SweepConfig, data)
    envs = {}
    if not isinstance(sc.environments, dict) or not sc.environments:
        raise C.ConfigError("environments: expected a non-empty mapping of name to {config, overrides}")
    for name, entry in sc.environments.items():
        if isinstance(entry, str):
            entry = {"config": entry}
        if not re.fullmatch(r"[A-Za-z0-9_.-]+", str(name)):
            raise C.ConfigError(f"environments.{name}: names become directories; use letters, digits, _ . -")
        envs[name] = C.build_typed(EnvEntry, entry, f"environments.{name}")
    for a in sc.algorithms:
        if a not in C.ALGO_NAMES:
            raise C.ConfigError(f"algorithms: unknown algorithm {a!r}; valid choices: {list(C.ALGO_NAMES)}")
    for a in sc.per_algorithm:
        if a not in C.ALGO_NAMES:
            raise C.ConfigError(f"per_algorithm.{a}: unknown algorithm; valid choices: {list(C.ALGO_NAMES)}")
    if not sc.algorithms or not sc.seeds:
        raise C.ConfigError("algorithms and seeds: each needs at least one entry")
    if len(set(sc.seeds)) != len(sc.seeds) or len(set(sc.algorithms)) != len(sc.algorithms):
        raise C.ConfigError("algorithms and seeds: entries must be distinct")
    if sc.mode not in MODES:
        raise C.ConfigError(f"mode: {sc.mode!r} is not one of {list(MODES)}")
    if sc.concurrency < 0 or sc.max_retries < 0 or sc.jax_threads < 0 or sc.pack_seeds < 0:
        raise C.ConfigError("concurrency, max_retries, jax_threads, pack_seeds: must be >= 0")
    if sc.pack_seeds > 1 and sc.mode != "fused":
        raise C.ConfigError(f"pack_seeds: vmapped seeds train in one fused program; mode {sc.mode!r} runs a "
                            "program per run (set pack_seeds: 0)")
    if sc.resources.num_cpus < 0 or sc.resources.num_gpus < 0:
        raise C.ConfigError("resources: num_cpus and num_gpus must be >= 0")
    sc = dataclasses.replace(sc, environments=envs)
    out = out or sc.out or str(Path("runs") / "sweeps" / sc.name)
    return dataclasses.replace(sc, out=str(Path(out).absolute()))


def _resolve_preset(name: str, sweep_file: Path) -> Path:
    from decadqn_core import presets

    local = sweep_file.parent / name
    if local.suffix in (".yaml", ".yml") and local.exists():
        return local
    return presets.resolve(name)


def plan(sc: SweepConfig, sweep_file: str | Path) -> list[PlannedRun]:
    """Every run of the sweep with its validated config; any config error fails here,
    before a single run starts."""
    runs = []
    root = Path(sc.out)
    for env_name, entry in sc.environments.items():
        preset = _resolve_preset(entry.config, Path(sweep_file))
        for algo in sc.algorithms:
            for seed in sc.seeds:
                key = f"{env_name}/{algo}/seed{seed}"
                overrides = (_override_strings(sc.overrides, "overrides")
                             + _override_strings(entry.overrides, f"environments.{env_name}.overrides")
                             + _override_strings(sc.per_algorithm.get(algo, {}), f"per_algorithm.{algo}")
                             + [f"algo.name={algo}", f"train.seed={seed}", "run.progress_bar=false",
                                f"run.run_dir={json.dumps(str(root))}", f"run.name={sc.name}"])
                try:
                    cfg = C.load(preset, overrides)
                except C.ConfigError as exc:
                    raise C.ConfigError(f"run {key}: {exc}") from exc
                runs.append(PlannedRun(key, env_name, algo, seed, root / env_name / algo / f"seed{seed}",
                                       C.to_dict(cfg), f"{sc.name}/{key}"))
    return runs


def _comparable(config: dict) -> dict:
    # Where a run lives, whether it draws a progress bar and where else it logs its curves
    # (a run finished before the logging section existed has none) do not change what it
    # computes; the JSON round trip makes tuples (a loaded config) and lists (its YAML file)
    # the same. The config goes through from_dict first, so a run finished before a key
    # existed compares equal when the key's default is what it ran with (new keys keep
    # the old behaviour at their default); a stored config that no longer loads is changed.
    try:
        config = C.to_dict(C.from_dict(config))
    except C.ConfigError:
        pass
    return json.loads(json.dumps({k: v for k, v in config.items() if k not in ("run", "logging")}))


def existing_state(run: PlannedRun) -> str:
    """finished (same config, summary of a completed run), interrupted (same config, stopped
    before its end: carried on by the next attempt), changed (another config), failed (an
    error recorded), partial (started, no summary) or new."""
    summary = run.path / "summary.json"
    if summary.exists():
        stored = run.path / "config.yaml"
        if stored.exists() and _comparable(yaml.safe_load(stored.read_text())) == _comparable(run.config):
            try:
                completed = json.loads(summary.read_text()).get("completed", True)
            except (OSError, ValueError):
                return "partial"
            return "finished" if completed else "interrupted"
        return "changed"
    if (run.path / ERROR_FILE).exists():
        return "failed"
    from services.launch.fused_run import has_resume_state

    stored = run.path / "config.yaml"
    if (has_resume_state(run.path) and stored.exists()
            and _comparable(yaml.safe_load(stored.read_text())) == _comparable(run.config)):
        return "interrupted"  # a resumed attempt that ended before its summary: its state is still there
    if (run.path / "curves.jsonl").exists():
        return "partial"
    return "new"


# -- one run, inside a Ray task -----------------------------------------------------------------
def _prepare_process(num_cpus: float, num_gpus: float, jax_threads: int, compile_cache: str) -> None:
    """Process settings for JAX, before it is imported (each run gets a fresh worker); JAX
    itself is not imported here."""
    threads = jax_threads or max(1, math.ceil(num_cpus))
    if num_gpus == 0 and threads == 1 and "XLA_FLAGS" not in os.environ:
        # XLA:CPU would otherwise run its Eigen pool over every core, which the runs share.
        os.environ["XLA_FLAGS"] = "--xla_cpu_multi_thread_eigen=false"
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ.setdefault(var, str(threads))
    if 0 < num_gpus < 1:
        # Runs sharing a GPU must not each preallocate most of its memory.
        os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    compile_cache = resolve_compile_cache(compile_cache)
    if not compile_cache:
        return
    if "jax" in sys.modules:
        import jax

        jax.config.update("jax_compilation_cache_dir", compile_cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", compile_cache_min_secs())
    else:
        # JAX reads these when it is imported. Set here instead of importing JAX to set them:
        # a local or cluster run's task only starts `decadqn train` (which inherits them) and
        # would pay JAX's import (seconds, ~230 MiB) for nothing.
        os.environ["JAX_COMPILATION_CACHE_DIR"] = compile_cache
        os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = str(compile_cache_min_secs())


def execute(job: dict) -> list[dict]:
    """Run the planned runs of one task (one, or the packed seeds of one program) and report
    each; never raises for a failure of the runs themselves."""
    started = time.time()
    paths = [Path(p) for p in job["paths"]]
    results = [{"key": k, "state": "failed", "wall_s": 0.0, "summary": None, "error": None, "files": {}}
               for k in job["keys"]]
    try:
        for path in paths:
            path.mkdir(parents=True, exist_ok=True)
            (path / ERROR_FILE).unlink(missing_ok=True)
        _prepare_process(job["num_cpus"], job["num_gpus"], job["jax_threads"], job["compile_cache"])
        cfg = C.from_dict(job["config"])
        if job["mode"] == "fused":
            from services.launch.fused_run import train_into

            if len(paths) > 1:
                summaries = train_into(C.replace(cfg, train={"num_seeds": len(paths)}), paths,
                                       run_label=job["labels"], resume=job.get("resume", False))
            else:
                summaries = [train_into(cfg, paths[0], run_label=job["labels"][0], resume=job.get("resume", False))]
        else:
            summaries = [_train_distributed(cfg, paths[0], job)]
        for result, summary in zip(results, summaries):
            # A run asked to stop (the sweep's signal) returns its summary, not completed.
            result.update(state="finished" if summary.get("completed", True) else "interrupted", summary=summary)
    except Exception:  # noqa: BLE001 -- any failure of a run is that run's result, not the sweep's
        error = traceback.format_exc()[-ERROR_TAIL:]
        for result, path in zip(results, paths):
            result["error"] = error
            try:
                (path / ERROR_FILE).write_text(error)
            except OSError:
                pass
    for result, path in zip(results, paths):
        result["wall_s"] = time.time() - started
        # The driver may not share this node's filesystem: it gets the files to write itself.
        for name in ("config.yaml", "curves.jsonl", "summary.json", ERROR_FILE):
            if (path / name).exists():
                result["files"][name] = (path / name).read_text()
    return results


def pack(todo: list, size: int) -> list[list]:
    """Tasks of the runs to do: runs of one environment and algorithm whose seeds follow each
    other (k, k+1, ...) go together, up to `size` a task; otherwise one run a task."""
    if size <= 1:
        return [[item] for item in todo]
    tasks: list[list] = []
    for item in todo:
        run = item[0]
        last = tasks[-1][-1][0] if tasks else None
        if (last is not None and len(tasks[-1]) < size and (last.environment, last.algorithm)
                == (run.environment, run.algorithm) and run.seed == last.seed + 1):
            tasks[-1].append(item)
        else:
            tasks.append([item])
    return tasks


def _train_distributed(cfg: C.Config, path: Path, job: dict) -> dict:
    """local/cluster runs start their own roles and Ray connection: a child process.
    `decadqn train --resume DIR` trains into exactly DIR, from its checkpoints if any."""
    import subprocess

    from decadqn_core.curves import RunDir

    RunDir(path).write_config(cfg)
    env = dict(os.environ)
    if job["mode"] == "cluster" and job.get("ray_address"):
        env["RAY_ADDRESS"] = job["ray_address"]  # its roles join the sweep's cluster
    else:
        env.pop("RAY_ADDRESS", None)  # local mode starts a Ray instance of its own
    log = path / "train.log"
    with log.open("a") as f:
        child = subprocess.Popen([sys.executable, "-m", "services.cli", "train", "--resume", str(path),
                                  "--mode", job["mode"], "--no-progress"], stdout=f, stderr=subprocess.STDOUT,
                                 env=env, preexec_fn=_stop_with_parent)
        try:
            rc = child.wait()
        except KeyboardInterrupt:
            # The sweep's stop (ray.cancel interrupts this task): the run stops as its own
            # SIGTERM asks it, checkpointing every role; a second interrupt ends it at once.
            child.send_signal(signal.SIGTERM)
            try:
                rc = child.wait()
            except KeyboardInterrupt:
                child.kill()
                raise
    if rc == INTERRUPTED_RC and (path / "summary.json").exists():
        return json.loads((path / "summary.json").read_text())
    if rc != 0 or not (path / "summary.json").exists():
        raise RuntimeError(f"decadqn train exited with {rc}; the end of {log}:\n{log.read_text()[-ERROR_TAIL:]}")
    return json.loads((path / "summary.json").read_text())


def _private_tmpdir_for_ray(start) -> None:
    """start() (a local Ray instance) with TMPDIR a directory of this process's own, removed
    at exit: Ray's dashboard starts its modules through a multiprocessing forkserver whose
    /tmp/pymp-* folder a stopped dashboard leaves behind. This process's TMPDIR is restored."""
    import atexit
    import shutil
    import tempfile

    tmp = tempfile.mkdtemp(prefix="decadqn-ray-tmp-")
    before = os.environ.get("TMPDIR")
    os.environ["TMPDIR"] = tmp
    try:
        start()
    finally:
        if before is None:
            os.environ.pop("TMPDIR", None)
        else:
            os.environ["TMPDIR"] = before
    import ray

    def clean() -> None:
        ray.shutdown()
        shutil.rmtree(tmp, ignore_errors=True)

    atexit.register(clean)


def _stop_with_parent() -> None:
    """In the child before exec: SIGTERM when this task's worker dies (ray.cancel(force=True)
    kills it without a word), so the run checkpoints and stops instead of training on, with
    its Ray, as an orphan. Linux's PR_SET_PDEATHSIG; elsewhere nothing."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG = 1
    except (OSError, AttributeError):
        pass


# -- the driver -------------------------------------------------------------------------------
def _record(entry: dict, result: dict | None = None, **extra) -> dict:
    if result is not None:
        s = result.get("summary") or {}
        entry.update(state=result["state"], wall_s=round(result["wall_s"], 1), error=result.get("error"),
                     env_steps=s.get("env_steps"), final_test_return=s.get("final_test_return"),
                     final_test_win_rate=s.get("final_test_win_rate"))
    entry.update(extra)
    return entry


def _entry_from_files(run: PlannedRun, state: str) -> dict:
    s = json.loads((run.path / "summary.json").read_text()) if (run.path / "summary.json").exists() else {}
    return {"key": run.key, "environment": run.environment, "algorithm": run.algorithm, "seed": run.seed,
            "run_dir": str(run.path), "state": state, "skipped": state == "finished", "wall_s": s.get("wall_s"),
            "env_steps": s.get("env_steps"), "final_test_return": s.get("final_test_return"),
            "final_test_win_rate": s.get("final_test_win_rate"), "error": None}


def _write_summary(sc: SweepConfig, entries: list[dict], started: float, done: bool) -> Path:
    counts: dict[str, int] = {}
    for e in entries:
        counts[e["state"]] = counts.get(e["state"], 0) + 1
    counts["skipped"] = sum(1 for e in entries if e.get("skipped"))
    body = {"name": sc.name, "sweep_dir": sc.out, "mode": sc.mode, "started_unix": started,
            "updated_unix": time.time(), "complete": done, "counts": counts, "runs": entries}
    return write_atomic(Path(sc.out) / SUMMARY, json.dumps(body, indent=2))


def format_table(entries: list[dict]) -> str:
    head = f"{'run':<40} {'state':<9} {'wall s':>7} {'env steps':>10} {'final return':>12} {'win rate':>8}"
    lines = [head, "-" * len(head)]
    for e in entries:
        def num(v, fmt):
            return "-" if v is None else format(v, fmt)
        state = e["state"] + (" (skipped)" if e.get("skipped") else "")
        lines.append(f"{e['key']:<40} {state:<9} {num(e.get('wall_s'), '.0f'):>7} {num(e.get('env_steps'), 'd'):>10} "
                     f"{num(e.get('final_test_return'), '.3f'):>12} {num(e.get('final_test_win_rate'), '.3f'):>8}")
    return "\n".join(lines)


def run_sweep(sc: SweepConfig, runs: list[PlannedRun], address: str | None = None,
              local_cpus: float | None = None) -> list[dict]:
    import ray

    started = time.time()
    Path(sc.out).mkdir(parents=True, exist_ok=True)
    entries = []
    todo: list[tuple[PlannedRun, dict]] = []
    for r in runs:
        state = existing_state(r)
        entry = _entry_from_files(r, "finished" if state == "finished" else "pending")
        entry["previous"] = state
        entries.append(entry)
        if state != "finished":
            todo.append((r, entry))
    print(f"sweep {sc.name}: {len(runs)} runs, {len(runs) - len(todo)} already finished (skipped), "
          f"{len(todo)} to run; directory {sc.out}", flush=True)
    _write_summary(sc, entries, started, done=not todo)
    if not todo:
        return entries

    if not ray.is_initialized():
        kwargs: dict[str, Any] = {"address": address, "log_to_driver": True}
        if address is None and not os.environ.get("RAY_ADDRESS") and local_cpus:
            kwargs["num_cpus"] = local_cpus
        # The node a local sweep starts gets Ray's fixed 30 s to register, which a loaded
        # machine can miss: started again, as a local run's is (services/launch/run_local.py).
        from services.launch.run_local import init_local_ray

        if kwargs["address"] is None and not os.environ.get("RAY_ADDRESS"):
            _private_tmpdir_for_ray(lambda: init_local_ray(**kwargs))
        else:
            init_local_ray(**kwargs)
    print(f"ray: {ray.cluster_resources()}", flush=True)
    gcs = ray.get_runtime_context().gcs_address
    task = ray.remote(max_calls=1)(execute)  # a fresh worker per run: JAX state and GPU memory go with it
    res = sc.resources
    pending = pack(todo, sc.pack_seeds)
    limit = sc.concurrency or len(pending)
    in_flight: dict = {}
    finished = 0

    def take(ref, group) -> None:
        nonlocal finished
        try:
            results = ray.get(ref)
        except ray.exceptions.TaskCancelledError:
            # Ended at once (a second signal, or past the stop's grace): whatever it saved last
            # is what the next attempt finds; a task cancelled before it started is pending.
            results = [{"key": r.key, "state": "interrupted" if (r.path / "curves.jsonl").exists() else "pending",
                        "wall_s": 0.0, "summary": None,
                        "error": f"ended by the sweep's {stop.name()} before it saved", "files": {}}
                       for r, _ in group]
        except (ray.exceptions.RayError, OSError) as exc:
            # The worker or its node died (after the retries): its runs failed, the sweep goes on.
            results = [{"key": r.key, "state": "failed", "wall_s": 0.0, "summary": None,
                        "error": (_stall_report(r.path) or f"{type(exc).__name__}: {exc}")[-ERROR_TAIL:],
                        "files": {}} for r, _ in group]
        for (r, entry), result in zip(group, results):
            _adopt_files(r.path, result)
            _record(entry, result)
            finished += 1
            tail = "" if result["state"] == "finished" else f": {(result['error'] or '').strip().splitlines()[-1:]}"
            print(f"[{finished}/{len(todo)}] {result['state']} {r.key} in {result['wall_s']:.0f} s"
                  f" (final test return {entry.get('final_test_return')}){tail}", flush=True)

    with _SweepSignals() as stop:
        while (pending and not stop.asked) or in_flight:
            while pending and len(in_flight) < limit and not stop.asked:
                group = pending.pop(0)
                for r, entry in group:
                    # A new attempt: an earlier one's error must not mark this one failed on a shared disk.
                    (r.path / ERROR_FILE).unlink(missing_ok=True)
                    (r.path / "stall.txt").unlink(missing_ok=True)
                    _record(entry, state="running", skipped=False)
                first = group[0][0]
                job = {"keys": [r.key for r, _ in group], "paths": [str(r.path) for r, _ in group],
                       "labels": [r.label for r, _ in group], "config": first.config, "mode": sc.mode,
                       "num_cpus": res.num_cpus, "num_gpus": res.num_gpus, "jax_threads": sc.jax_threads,
                       "compile_cache": sc.compile_cache, "ray_address": gcs,
                       "resume": all(entry.get("previous") == "interrupted" for _, entry in group)}
                name = first.key if len(group) == 1 else f"{first.key}+{len(group) - 1}"
                ref = task.options(num_cpus=res.num_cpus, num_gpus=res.num_gpus, max_retries=sc.max_retries,
                                   retry_exceptions=False, name=f"decadqn-run:{name}").remote(job)
                in_flight[ref] = group
            _write_summary(sc, entries, started, done=False)
            if stop.asked and not stop.cancelled:
                # Each run in flight stops as its own SIGTERM would stop it (ray.cancel
                # interrupts the task's main thread: a fused run saves after its chunk).
                print(f"decadqn sweep: {stop.name()}: asking the {len(in_flight)} run(s) in flight to stop and "
                      f"save (at most {STOP_GRACE_S:.0f} s; again to end them at once); {len(pending)} not started",
                      flush=True)
                for ref in in_flight:
                    ray.cancel(ref, force=False)
                stop.cancelled = time.monotonic()
            if stop.cancelled and (stop.count > 1 or time.monotonic() - stop.cancelled > STOP_GRACE_S) \
                    and not stop.forced:
                print(f"decadqn sweep: ending the {len(in_flight)} run(s) still in flight", flush=True)
                for ref in in_flight:
                    ray.cancel(ref, force=True)
                stop.forced = True
            ready, _ = ray.wait(list(in_flight), num_returns=1, timeout=WAIT_TICK_S)
            for ref in ready:
                take(ref, in_flight.pop(ref))
            if ready:
                _write_summary(sc, entries, started, done=not pending and not in_flight)
    if stop.asked:
        for _, entry in (item for group in pending for item in group):
            _record(entry, state="pending")
        _write_summary(sc, entries, started, done=False)
        raise SweepStopped(stop.name(), entries)
    return entries


class SweepStopped(Exception):
    def __init__(self, signal_name: str, entries: list[dict]):
        super().__init__(signal_name)
        self.signal_name, self.entries = signal_name, entries


class _SweepSignals(StopSignalHandler):
    """SIGTERM and SIGINT recorded for the driver's loop (which acts on them within a tick);
    each further one counts (a second ends the runs at once)."""

    def __init__(self):
        self.signals: list[int] = []
        self.cancelled = 0.0
        self.forced = False

    def _handler(self, signum, frame) -> None:
        self.signals.append(signum)

    @property
    def asked(self) -> bool:
        return bool(self.signals)

    @property
    def count(self) -> int:
        return len(self.signals)

    def name(self) -> str:
        return signal.Signals(self.signals[0]).name if self.signals else ""



def _stall_report(path: Path) -> str | None:
    """The watchdog's report of a run whose process it ended (decadqn_core/watchdog.py): its
    first line says what stalled, the stacks follow."""
    try:
        return (path / "stall.txt").read_text()[:ERROR_TAIL // 2] or None
    except OSError:
        return None


def _adopt_files(path: Path, result: dict) -> None:
    """Write a run's files where the driver keeps them, unless the task's node already did
    (one machine, or a shared filesystem)."""
    files = result.get("files") or {}
    if not files or (path / "summary.json").exists() or (path / ERROR_FILE).exists():
        return
    try:
        path.mkdir(parents=True, exist_ok=True)
        for name, text in files.items():
            (path / name).write_text(text)
    except OSError as exc:
        result["state"] = "failed"
        result["error"] = (result.get("error") or "") + f"\nthe sweep driver could not write {path}: {exc}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="decadqn sweep", description=__doc__.splitlines()[0])
    ap.add_argument("sweep_file", help="a sweep YAML, e.g. configs/sweeps/ci.yaml")
    ap.add_argument("--out", help="sweep directory (default: the file's `out`, else runs/sweeps/<name>)")
    ap.add_argument("--concurrency", type=int, help="runs in flight at once (0: as resources admit)")
    ap.add_argument("--num-cpus", type=float, dest="num_cpus", help="CPUs each run reserves")
    ap.add_argument("--num-gpus", type=float, dest="num_gpus", help="GPUs each run reserves")
    ap.add_argument("--only", metavar="REGEX", help="only the runs whose key (env/algo/seedK) matches")
    ap.add_argument("--address", help="Ray cluster address (default: the job's cluster, $RAY_ADDRESS, else local)")
    ap.add_argument("--local-cpus", type=float, help="CPUs of a local Ray instance started for the sweep")
    ap.add_argument("--pack-seeds", type=int, dest="pack_seeds", metavar="K",
                    help="fused sweeps: train up to K consecutive seeds of a run vmapped in one task")
    ap.add_argument("--dry-run", action="store_true", help="print the runs and their states; start nothing")
    args = ap.parse_args(sys.argv[1:] if argv is None else argv)
    try:
        sc = load(args.sweep_file, args.out)
        if args.concurrency is not None:
            sc = dataclasses.replace(sc, concurrency=args.concurrency)
        if args.pack_seeds is not None:
            if args.pack_seeds < 0 or (args.pack_seeds > 1 and sc.mode != "fused"):
                raise C.ConfigError(f"--pack-seeds {args.pack_seeds}: needs a fused sweep and K >= 0")
            sc = dataclasses.replace(sc, pack_seeds=args.pack_seeds)
        if args.num_cpus is not None or args.num_gpus is not None:
            sc = dataclasses.replace(sc, resources=Resources(
                num_cpus=sc.resources.num_cpus if args.num_cpus is None else args.num_cpus,
                num_gpus=sc.resources.num_gpus if args.num_gpus is None else args.num_gpus))
        runs = plan(sc, args.sweep_file)
        if args.only:
            runs = [r for r in runs if re.search(args.only, r.key)]
    except (C.ConfigError, re.error) as exc:
        print(f"decadqn sweep: {exc}", file=sys.stderr)
        return 2
    if args.dry_run:
        for r in runs:
            print(f"{r.key:<40} {existing_state(r):<9} {r.path}")
        return 0
    try:
        entries = run_sweep(sc, runs, address=args.address, local_cpus=args.local_cpus)
    except SweepStopped as stopped:
        print(format_table(stopped.entries))
        states = [e["state"] for e in stopped.entries]
        print(f"decadqn sweep: stopped by {stopped.signal_name}: {states.count('interrupted')} run(s) interrupted, "
              f"{states.count('pending')} not started, {states.count('finished')} finished; summary "
              f"{Path(sc.out) / SUMMARY}; rerun the same command to carry on", file=sys.stderr, flush=True)
        return 130 if stopped.signal_name == "SIGINT" else 143
    print(format_table(entries))
    print(f"summary: {Path(sc.out) / SUMMARY}")
    failed = [e for e in entries if e["state"] != "finished"]
    if failed:
        print(f"decadqn sweep: {len(failed)} of {len(entries)} runs did not finish: "
              f"{[e['key'] for e in failed]}; rerun the same command to retry them", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
