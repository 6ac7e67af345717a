"""A fused (one-process) training run with its Prometheus metrics.

`decadqn train --mode fused` and the sweep's fused runs both come through here, so every
fused run exports the same metrics and announces itself to Prometheus the same way.
"""
from __future__ import annotations

import json
from pathlib import Path

from decadqn_core import config as C
from decadqn_core.curves import RunDir
from services.launch.stop_signals import StopSignalHandler


def train(cfg: C.Config, run, *, run_label: str | None = None, progress: bool | None = None, resume=None):
    """Train cfg into `run`, exporting its curve rows as metrics (services.metrics of cfg) and
    to the loggers of cfg.logging, with the run's provenance.json.

    Returns the fused trainer's summary. `run_label` is the `run` label of the metrics
    (default: the run directory's name). With train.num_seeds = S > 1, `run` is the list of
    the S seeds' run directories (each written as the run of its seed alone, with its own
    metrics endpoint) and the list of their summaries is returned.
    """
    import jax

    from decadqn_core.fused import FusedTrainer, seed_config
    from services.observe import metrics as M

    seeds = cfg.train.num_seeds
    runs = list(run) if isinstance(run, (list, tuple)) else [run]
    if len(runs) != seeds:
        raise ValueError(f"train.num_seeds={seeds} needs {seeds} run directories, got {len(runs)}")
    served_all, hooks = [], []
    # From here to the last save: a signal before training starts stops it after its first
    # chunk (with a resume state), never unsaved (a sweep's stop can come at any moment).
    guard = _stop_on_signals(None).__enter__()
    try:
        for i, r in enumerate(runs):
            cfg_i = seed_config(cfg, i) if seeds > 1 else cfg
            label = _label(run_label, i, r)
            served = M.serve_run_metrics(cfg_i, label, role="fused")
            served_all.append(served)
            hooks.append(_exporting(served))
            r.begin(cfg_i, "fused")
            if seeds > 1:
                write_group(r, runs, i)
        live = [s for s in served_all if s is not None]
        trainer = FusedTrainer(cfg)
        guard.attach(trainer)
        if resume is not None:
            resume = _load_resume(trainer, runs)
        every = cfg.train.save_interval
        saved_at = [0]

        def on_chunk(state):
            steps = int(jax.device_get(state.env_step).reshape(-1)[0])
            if every and steps - saved_at[0] >= every:
                saved_at[0] = steps
                save_learner_states(trainer, state, runs)

        out = trainer.train(runs if seeds > 1 else runs[0], progress=progress, on_chunk=on_chunk,
                            on_row=hooks if seeds > 1 else hooks[0],
                            on_stall=lambda _: [s.set_stalled() for s in live],
                            on_beat=lambda t: [s.set_progress_time(t) for s in live], resume=resume)
        save_learner_states(trainer, trainer.final_state, runs)
        if not (out[0] if seeds > 1 else out)["summary"]["completed"]:
            save_resume(trainer, runs[0])
    finally:
        guard.__exit__()
        for served in served_all:
            if served is not None:
                served.close()
        for r in runs:
            r.end()
    return [o["summary"] for o in out] if seeds > 1 else out["summary"]


RESUME_DIR = ("checkpoints", "fused")


class _stop_on_signals(StopSignalHandler):
    """Ctrl-C or SIGTERM asks the trainer to stop after its chunk (a state caught mid-chunk
    is gone: the chunk donates it); a second one stops at once. One that comes before the
    trainer exists is kept for it (attach)."""

    def __init__(self, trainer):
        self.trainer = trainer
        self.asked = False

    def attach(self, trainer) -> None:
        self.trainer = trainer
        if self.asked:
            trainer.request_stop()

    def _handler(self, signum, frame) -> None:
        import signal

        if self.asked and (self.trainer is None or getattr(self.trainer, "_stop_requested", False)):
            raise KeyboardInterrupt
        self.asked = True
        print(f"\n{signal.Signals(signum).name}: stopping after this chunk to save the run "
              "(again to stop at once)", flush=True)
        if self.trainer is not None:
            self.trainer.request_stop()


def save_resume(trainer, run: RunDir):
    """Everything a stopped single-seed fused run needs to go on exactly as if unbroken: the
    whole fused state (networks, optimizer, replay buffer, envs, keys) and the next test's
    env step, in the learner checkpoint format (checksummed, atomic)."""
    import jax

    from decadqn_core.fused import first_seed
    from services.roles import checkpoint as ckpt

    state, next_test = trainer.resume_point()
    # Vmapped seeds share one schedule: their counters are equal, and the whole state (every
    # seed's) goes into the first seed's directory, which the group file names.
    counters = {"iteration": int(first_seed(state.iteration)), "env_steps": int(first_seed(state.env_step)),
                "grad_steps": int(first_seed(state.train.grad_steps)), "next_test": int(next_test),
                "num_seeds": trainer.num_seeds}
    path = ckpt.save(run.path.joinpath(*RESUME_DIR), jax.device_get(state), state.key, counters,
                     (run.path / "config.yaml").read_text(), keep=1)
    print(f"resume state: {path}", flush=True)
    return path


GROUP_FILE = "vmapped_seeds.json"


def write_group(run: RunDir, runs: list[RunDir], index: int) -> None:
    """In each seed's directory of a vmapped run: every seed's directory, in order, and its
    own place, so that `--resume` of any of them finds the group (the resume state is in the
    first)."""
    from decadqn_files.atomic import write_atomic

    write_atomic(run.path / GROUP_FILE, json.dumps({"dirs": [str(r.path.resolve()) for r in runs], "index": index}))


def read_group(path) -> list:
    """The seed directories of the vmapped run `path` belongs to ([path] for a single run)."""
    f = RunDir(path).path / GROUP_FILE
    if not f.exists():
        return [RunDir(path).path]
    return [Path(d) for d in json.loads(f.read_text())["dirs"]]


def _load_resume(trainer, runs: list[RunDir]):
    from services.roles import checkpoint as ckpt

    run = runs[0]
    found = ckpt.load_latest(run.path.joinpath(*RESUME_DIR), trainer.init())
    if found is None:
        raise FileNotFoundError(f"{run.path}: no resume state in {'/'.join(RESUME_DIR)}/ (a fused run saves one "
                                "when it is stopped before its end)")
    state, _, counters, _, path = found
    print(f"resuming from {path} ({counters['env_steps']} env steps)", flush=True)
    for r in runs:
        _cut_curve(r, counters["env_steps"], counters["next_test"])
    return state, counters["next_test"]


def _cut_curve(run: RunDir, env_steps: int, next_test: int) -> None:
    """Rows logged after the resume state was taken (a crash between the two) would be
    logged again: kept are the train rows up to its env steps and the tests before its next."""
    from decadqn_files.atomic import write_atomic

    if not run.curves.exists():
        return
    lines = run.curves.read_text().splitlines()
    keep = []
    for line in lines:
        try:
            row = json.loads(line)
        except ValueError:
            continue  # a row cut short by the crash
        steps = int(row.get("env_steps", 0))
        if (row.get("kind") == "test" and steps >= next_test) or (row.get("kind") != "test" and steps > env_steps):
            continue
        keep.append(line)
    if len(keep) != len(lines):
        write_atomic(run.curves, "".join(x + "\n" for x in keep))


def clear_resume_state(path) -> None:
    """A run that starts again from nothing: an older attempt's resume state must not be
    taken for its own later (its curve would go on from another trajectory)."""
    import shutil

    shutil.rmtree(RunDir(path).path.joinpath(*RESUME_DIR), ignore_errors=True)


def save_learner_states(trainer, state, runs: list[RunDir]) -> list:
    """Each seed's learner state (online and target networks, U, the optimizer state, the
    counters) of the fused `state` in its run directory, in the learner checkpoint format
    that local and cluster runs write (services/roles/checkpoint.py: checksummed, atomic):
    `decadqn eval` and `decadqn render` read either. Only the learner's part comes to the
    host, once for all seeds (not the replay buffer). Returns the files."""
    import json

    import jax

    from decadqn_core.networks.param_table import counts_of
    from services.roles import checkpoint as ckpt

    train, key, env_step = jax.device_get((state.train, state.key, state.env_step))
    paths = []
    for i, run in enumerate(runs):
        train_i, key_i, steps_i = trainer._seed((train, key, env_step), i)
        counters = {"grad_steps": int(train_i.grad_steps), "env_steps": int(steps_i)}
        path = ckpt.save(run.path / "checkpoints" / "learner", train_i, key_i, counters,
                         (run.path / "config.yaml").read_text())
        counts = counts_of(train_i.params, trainer.cfg, trainer.spec.name, trainer.spec.num_agents)
        run.write_atomic("param_counts.json", json.dumps(counts, default=int))
        print(f"parameters: {path}", flush=True)
        paths.append(path)
    return paths


def _label(run_label, i: int, run: RunDir) -> str:
    """Seed i's `run` label: given one per seed (a packed sweep task), or one for the run."""
    if isinstance(run_label, (list, tuple)):
        return run_label[i]
    return run_label or run.path.name


def _exporting(served):
    """The on_row hook that exports a run's rows to its metrics endpoint (None without one)."""
    if served is None:
        return None
    served.set_staleness(0)  # one program: the agents always act with the newest parameters
    print(f"metrics: http://{served.exporter.address}/metrics (discovery file {served.target.path})", flush=True)

    def on_row(row: dict) -> None:
        served.observe_row(row)
        if row.get("kind") == "train":
            # Every gradient step is a new parameter version in fused mode.
            served.set_param_version(row["grad_steps"])

    return on_row


def run_fused(cfg: C.Config, resume_dir=None, overrides: list[str] | None = None) -> int:
    """What `decadqn train --mode fused` does: a new run directory (one per seed of a vmapped
    run), training, a short report; resume_dir: carry on a stopped one."""
    import sys

    from decadqn_core.fused import seed_config
    from services.observe import metrics as M
    from services.observe.run_plot import finish

    try:
        M.parse_config(cfg)  # a bad services.metrics fails before anything is created or compiled
    except C.ConfigError as exc:
        print(f"decadqn train: {exc}", file=sys.stderr)
        return 2
    seeds = cfg.train.num_seeds
    if resume_dir is not None:
        # Any seed's directory of a vmapped run resumes the whole group, from the first's state.
        group = read_group(resume_dir)
        if len(group) > 1:
            # The first seed's config is the group's (seed_config: train.seed + i, alone).
            first = C.load(group[0] / "config.yaml", overrides or [])
            cfg = C.replace(first, train={"num_seeds": len(group)}, run={"progress_bar": cfg.run.progress_bar})
            seeds = len(group)
        runs = [RunDir(d) for d in group]
        resume_dir = runs[0].path
    else:
        runs = [RunDir.create(seed_config(cfg, i) if seeds > 1 else cfg, "fused") for i in range(seeds)]
    for run in runs:
        print(f"run directory: {run.path}", flush=True)
    try:
        summaries = train(cfg, runs if seeds > 1 else runs[0], resume=resume_dir)
    except FileNotFoundError as exc:
        print(f"decadqn train: {exc}", file=sys.stderr)
        return 2
    for run, s in zip(runs, summaries if seeds > 1 else [summaries]):
        seed = f"seed {cfg.train.seed + s.get('seed_index', 0)}: " if seeds > 1 else ""
        print(f"{seed}done: {s['env_steps']} env steps, {s['grad_steps']} gradient steps in {s['wall_s']:.0f} s "
              f"({s['env_steps_per_s']:.0f} env steps/s{f' per seed, {seeds} vmapped' if seeds > 1 else ''})")
        for line in finish(run.path, s, cfg.env.name == "smax"):
            print(line)
        print(f"curve: {run.curves}")
        print(f"summary: {run.path / 'summary.json'}")
        if not s.get("completed", True):
            print(f"interrupted: resume with: decadqn train --resume {runs[0].path}"
                  + (f" (all {seeds} vmapped seeds)" if seeds > 1 else ""))
    first = summaries[0] if seeds > 1 else summaries
    return 0 if first.get("completed", True) else 130


def has_resume_state(path) -> bool:
    from services.roles import checkpoint as ckpt

    return bool(ckpt.list_checkpoints(RunDir(path).path.joinpath(*RESUME_DIR)))


def train_into(cfg: C.Config, path, *, run_label: str | None = None, progress: bool | None = False,
               resume: bool = False):
    """Train into exactly `path` (the sweep's deterministic run directories): a stale
    curves file of an interrupted attempt is dropped first, so curves hold one attempt.
    A vmapped run (train.num_seeds > 1) takes the list of its seeds' paths. resume: a
    run that was stopped and saved its resume state carries on from it, its curve with it
    (a vmapped one: all its seeds, from the state in the first's directory; without a resume
    state it starts again)."""
    from decadqn_core.fused import seed_config

    paths = list(path) if isinstance(path, (list, tuple)) else [path]
    # A packed task's seeds resume together when the state its first one saved is theirs.
    resume = (resume and has_resume_state(paths[0])
              and [Path(p).resolve() for p in read_group(paths[0])] == [Path(p).resolve() for p in paths])
    runs = []
    for i, p in enumerate(paths):
        run = RunDir(p)
        for name in (() if resume else ("curves.jsonl",)) + ("summary.json", "stall.txt"):
            (run.path / name).unlink(missing_ok=True)
        if not resume:
            clear_resume_state(run.path)
            run.write_config(seed_config(cfg, i) if len(paths) > 1 else cfg)
        runs.append(run)
    return train(cfg, runs if len(runs) > 1 else runs[0], run_label=run_label, progress=progress,
                 resume=runs[0].path if resume else None)
