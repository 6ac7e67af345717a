"""Export runs in marl-eval's JSON layout, so its tools (rliable-based plots and tables) read a
sweep of ours unchanged, and check a file against the layout's rules.

Layout (marl-eval's README): environment -> task -> algorithm -> run -> `step_<i>` ->
{"step_count": env steps, "elapsed_time": seconds, METRIC: [values]} for each evaluation,
plus `absolute_metrics` -> {METRIC: [values]} for the final one. Here: the environment is
`env.name` (smax, overcooked_v2, ...), the task the report's (the map or layout, or the
sweep's task name), the algorithm ours (dec_adqn, vdn, ...), a run one seed (`seed_<k>`), and
an evaluation one greedy test row of curves.jsonl. Each metric list holds the test's mean
over its episodes (our curves keep the mean and spread, not every episode's value), so a
statistic over the list is over runs, as marl-eval's aggregates are. `elapsed_time` is the
training wall time up to the test, summed from the train rows' env steps per second.

The checks follow marl-eval's documented rules for one environment: the same algorithms in
every task; no comma in an algorithm's name; the same number of runs for every task and
algorithm; the same number of steps in every run; the same metric names at every step
(step_count aside). marl-eval itself (the `id-marl-eval` package) pins pandas 1.4.4 and
neptune, which do not install within this project's constraints, so the rules are checked
here, as documented, and the test exports a real sweep layout through them.
"""
from __future__ import annotations

import json
from pathlib import Path

METRICS = {"test_return": "return", "test_win_rate": "win_rate", "test_shaped_return": "shaped_return"}


def _elapsed(run_dir: Path) -> list[tuple[int, float]]:
    """(env steps, training seconds so far) at each train row."""
    out, total, last = [], 0.0, 0
    for line in (run_dir / "curves.jsonl").read_text().splitlines():
        if not line.strip():
            continue
        row = json.loads(line)
        if row.get("kind") != "train" or not row.get("env_steps_per_s"):
            continue
        total += (row["env_steps"] - last) / row["env_steps_per_s"]
        last = row["env_steps"]
        out.append((row["env_steps"], total))
    return out


def _time_at(elapsed: list[tuple[int, float]], step: int) -> float:
    before = [t for s, t in elapsed if s <= step]
    return round(before[-1], 3) if before else 0.0


def export(runs) -> tuple[dict, list[str]]:
    """(the marl-eval document, notes on what was left out to keep its rules) from the
    report's runs (services.observe.report.find_runs)."""
    notes: list[str] = []
    by_env: dict[str, list] = {}
    for r in runs:
        by_env.setdefault(r.config["env"]["name"], []).append(r)
    doc: dict = {}
    for env, env_runs in by_env.items():
        # Equal steps: only the test env steps every run of the environment has.
        common = set.intersection(*({t["env_steps"] for t in r.tests} for r in env_runs))
        dropped = sum(len({t["env_steps"] for t in r.tests} - common) for r in env_runs)
        if dropped:
            notes.append(f"{env}: {dropped} test rows at env steps not every run has were left out")
        metrics = [k for k in METRICS if all(k in t for r in env_runs for t in r.tests if t["env_steps"] in common)]
        for r in env_runs:
            tests = sorted((t for t in r.tests if t["env_steps"] in common), key=lambda t: t["env_steps"])
            if not tests:
                continue
            elapsed = _elapsed(r.path)
            run: dict = {}
            for i, t in enumerate(tests):
                run[f"step_{i}"] = {"step_count": int(t["env_steps"]),
                                    "elapsed_time": _time_at(elapsed, t["env_steps"]),
                                    **{METRICS[k]: [float(t[k])] for k in metrics}}
            last = tests[-1]
            run["absolute_metrics"] = {"elapsed_time": _time_at(elapsed, last["env_steps"]),
                                       **{METRICS[k]: [float(last[k])] for k in metrics}}
            task = r.environment or r.label
            doc.setdefault(env, {}).setdefault(task, {}).setdefault(r.algorithm, {})[f"seed_{r.seed}"] = run
    return doc, notes


def check(doc: dict) -> dict[str, list[str]]:
    """Per environment, the rules it breaks (an empty list: a valid file for marl-eval)."""
    problems: dict[str, list[str]] = {}
    for env, tasks in doc.items():
        p: list[str] = []
        algos = [sorted(a) for a in tasks.values()]
        if any(a != algos[0] for a in algos):
            p.append(f"not the same algorithms in every task: {dict(zip(tasks, algos))}")
        p += [f"algorithm name {a!r} has a comma" for a in sorted({a for x in algos for a in x}) if "," in a]
        runs = {(t, a): len(rs) for t, by_algo in tasks.items() for a, rs in by_algo.items()}
        if len(set(runs.values())) > 1:
            p.append(f"not the same number of runs everywhere: {runs}")
        steps = {(t, a, r): len(steps) for t, by_algo in tasks.items() for a, rs in by_algo.items()
                 for r, steps in rs.items()}
        if len(set(steps.values())) > 1:
            p.append(f"not the same number of steps in every run: {steps}")
        names = {tuple(sorted(set(m) - {"step_count"})) for by_algo in tasks.values() for rs in by_algo.values()
                 for steps_ in rs.values() for m in steps_.values()}
        if len(names) > 1:
            p.append(f"not the same metrics at every step: {sorted(names)}")
        for by_algo in tasks.values():
            for rs in by_algo.values():
                for steps_ in rs.values():
                    if "absolute_metrics" not in steps_:
                        p.append("a run without absolute_metrics")
                    for k, m in steps_.items():
                        if k.startswith("step_") and not isinstance(m.get("step_count"), int):
                            p.append(f"{k} without an integer step_count")
        problems[env] = p
    return problems
