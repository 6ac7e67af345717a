"""`decadqn report SWEEP_DIR`: learning curves, tables and robust statistics of a sweep, from its run files.

    decadqn report runs/sweeps/ci [--out DIR] [--include-unfinished] [--reps 2000] [--seed 0]
                                  [--norm TASK=RANDOM:REFERENCE ...] [--metric TASK=KEY ...]
                                  [--pairs all|first]

Reads every run directory under SWEEP_DIR (config.yaml + curves.jsonl; finished when
summary.json exists) and groups them by **task**: the sweep's environment name, the <task> of
SWEEP_DIR/<task>/<algorithm>/seed<k> (as sweep_summary.json records it), so two matrix games
of one sweep stay two tasks. Run directories not in that layout (e.g. `decadqn train`'s
runs/<name>-<algo>-<env>-s<seed>-...) are grouped by their environment label
(curves.env_label: matrix_game, smax-3m, overcooked_v2-cramped_room), with a short hash of the
env section appended where runs with different env sections share a label. A sweep nested
deeper under SWEEP_DIR gets its path as a prefix (smax/3m). Writes into DIR (default
SWEEP_DIR/report):

* `<task>.png`: greedy test return (SMAX: test win rate) against env steps, one line per
  algorithm, mean ± standard error over seeds (the paper's Figures 2 and 3), and
  `curves.png` with every task side by side;
* `iqm.png`, `performance_profile.png`, `probability_of_improvement.png`,
  `iqm_per_task.png`: robust statistics with rliable (services/observe/robust_stats.py): the
  interquartile mean (and mean) of the normalized final scores across tasks with 95%
  stratified-bootstrap intervals, performance profiles with 95% bands, P(X > Y) for every
  pair of algorithms, and each task's IQM in its own metric;
* `results.md`: final values, mean ± s.e. over seeds, per task and algorithm; the
  normalization of each task; the robust statistics; the parameter counts per component
  (the paper's Tables 2 and 3); every run with its state;
* `results.json`: the same numbers, with every seed's value.

No Prometheus and no Ray: only the files the runs wrote.
"""
from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import math
from pathlib import Path
import sys

import numpy as np
import yaml

ALGO_ORDER = ("dec_adqn", "iql", "vdn", "qmix", "qplex")
ALGO_NAMES = {"dec_adqn": "Dec-ADQN", "iql": "IQL", "vdn": "VDN", "qmix": "QMIX", "qplex": "QPLEX"}
ALGO_COLORS = {"dec_adqn": "#d62728", "iql": "#7f7f7f", "vdn": "#1f77b4", "qmix": "#2ca02c", "qplex": "#9467bd"}


@dataclasses.dataclass
class Run:
    path: Path
    config: dict
    environment: str    # the task: the sweep's environment name (see the module docstring)
    algorithm: str
    seed: int
    finished: bool
    tests: list[dict]
    summary: dict | None
    label: str = ""     # curves.env_label of its config (matrix_game, smax-3m, ...)
    metric_key: str = ""  # --metric TASK=KEY: report this test column instead of the default

    @property
    def metric(self) -> str:
        return self.metric_key or metric_for(self.config)


def metric_for(config: dict) -> str:
    """SMAX is reported by win rate, everything else by (sparse) episodic return."""
    return "test_win_rate" if config["env"]["name"] == "smax" else "test_return"


METRIC_LABEL = {"test_win_rate": "test win rate", "test_return": "test return",
                # train.test_eps > 0: the same test episodes played ε-greedy (labelled as such)
                "test_eps_return": "ε-test return", "test_eps_win_rate": "ε-test win rate"}
METRICS = tuple(METRIC_LABEL)


SWEEP_SUMMARY = "sweep_summary.json"


def _sweep_tasks(root: Path) -> dict[Path, str]:
    """Run directory -> task name, from every sweep_summary.json under root (its runs' keys
    are <task>/<algorithm>/seed<k>, relative to the summary's directory)."""
    out: dict[Path, str] = {}
    for summary in sorted(root.rglob(SWEEP_SUMMARY)):
        try:
            entries = json.loads(summary.read_text()).get("runs", [])
        except (OSError, ValueError, AttributeError):
            continue
        prefix = summary.parent.relative_to(root).parts
        for e in entries:
            if isinstance(e, dict) and e.get("key") and e.get("environment"):
                out[(summary.parent / e["key"]).resolve()] = "/".join((*prefix, str(e["environment"])))
    return out


def _layout_task(root: Path, d: Path, algo: str, seed: int) -> str | None:
    """<task>/<algorithm>/seed<k> under root: the task, None for another layout."""
    parts = d.relative_to(root).parts
    if len(parts) < 2 or parts[-2] != algo or parts[-1] != f"seed{seed}":
        return None
    return "/".join(parts[:-2]) or root.resolve().name


def find_runs(root: str | Path) -> list[Run]:
    from decadqn_core import config as C
    from decadqn_core.curves import env_label

    root = Path(root)
    by_summary = _sweep_tasks(root)
    runs = []
    for cfg_path in sorted(root.rglob("config.yaml")):
        d = cfg_path.parent
        if not (d / "curves.jsonl").exists():
            continue
        raw = yaml.safe_load(cfg_path.read_text())
        cfg = C.from_dict(raw)
        tests = []
        for line in (d / "curves.jsonl").read_text().splitlines():
            if line.strip():
                row = json.loads(line)
                if row.get("kind") == "test":
                    tests.append(row)
        summary = json.loads((d / "summary.json").read_text()) if (d / "summary.json").exists() else None
        task = by_summary.get(d.resolve()) or _layout_task(root, d, cfg.algo.name, cfg.train.seed) or ""
        runs.append(Run(d, raw, task, cfg.algo.name, cfg.train.seed, summary is not None, tests, summary,
                        label=env_label(cfg)))
    # Not from a sweep: the environment label, told apart by its env section where it is shared.
    loose = [r for r in runs if not r.environment]
    for label in {r.label for r in loose}:
        same = [r for r in loose if r.label == label]
        envs = {json.dumps(r.config.get("env", {}), sort_keys=True) for r in same}
        for r in same:
            env = json.dumps(r.config.get("env", {}), sort_keys=True)
            r.environment = label if len(envs) == 1 else f"{label}-{hashlib.sha1(env.encode()).hexdigest()[:6]}"
    return runs


def mean_se(values) -> tuple[float, float]:
    """Mean and standard error of the mean (sample std / sqrt(n); 0 for one value)."""
    v = np.asarray(values, dtype=float)
    if v.size == 0:
        return math.nan, math.nan
    se = float(np.std(v, ddof=1) / np.sqrt(v.size)) if v.size > 1 else 0.0
    return float(np.mean(v)), se


def curve(runs: list[Run]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Steps, mean and s.e. over runs of their test metric, on the union of their test steps
    up to where the shortest run ends (interpolated where a run has no test at a step)."""
    series = []
    for r in runs:
        pts = [(row["env_steps"], row.get(r.metric)) for row in r.tests if row.get(r.metric) is not None]
        if pts:
            s, v = zip(*sorted(pts))
            series.append((np.asarray(s, float), np.asarray(v, float)))
    if not series:
        return np.array([]), np.array([]), np.array([])
    end = min(s[-1] for s, _ in series)
    grid = np.unique(np.concatenate([s[s <= end] for s, _ in series]))
    values = np.stack([np.interp(grid, s, v) for s, v in series])
    mean = values.mean(0)
    se = values.std(0, ddof=1) / np.sqrt(len(series)) if len(series) > 1 else np.zeros_like(mean)
    return grid, mean, se


def final_value(run: Run) -> float | None:
    vals = [row[run.metric] for row in run.tests if row.get(run.metric) is not None]
    return float(vals[-1]) if vals else None


def _sorted_algos(algos) -> list[str]:
    return sorted(algos, key=lambda a: (ALGO_ORDER.index(a) if a in ALGO_ORDER else len(ALGO_ORDER), a))


def group(runs: list[Run]) -> dict[str, dict[str, list[Run]]]:
    out: dict[str, dict[str, list[Run]]] = {}
    for r in runs:
        out.setdefault(r.environment, {}).setdefault(r.algorithm, []).append(r)
    for env in out:
        out[env] = {a: sorted(out[env][a], key=lambda r: r.seed) for a in _sorted_algos(out[env])}
    return dict(sorted(out.items()))


def _plot_env(ax, env: str, by_algo: dict[str, list[Run]]) -> str:
    metric = next(iter(by_algo.values()))[0].metric
    for algo, runs in by_algo.items():
        steps, mean, se = curve(runs)
        if steps.size == 0:
            continue
        color = ALGO_COLORS.get(algo)
        ax.plot(steps, mean, label=f"{ALGO_NAMES.get(algo, algo)} (n={len(runs)})", color=color, lw=1.5)
        ax.fill_between(steps, mean - se, mean + se, color=color, alpha=0.2, lw=0)
    ax.set_title(env)
    ax.set_xlabel("env steps")
    ax.set_ylabel(METRIC_LABEL[metric])
    ax.grid(alpha=0.3)
    ax.ticklabel_format(axis="x", style="sci", scilimits=(0, 0))
    return metric


def plot(groups: dict, out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    for env, by_algo in groups.items():
        fig, ax = plt.subplots(figsize=(5, 3.6), dpi=120)
        _plot_env(ax, env, by_algo)
        ax.legend(fontsize=8)
        fig.tight_layout()
        path = out / f"{_safe(env)}.png"
        fig.savefig(path)
        plt.close(fig)
        written.append(path)
    if groups:
        n = len(groups)
        cols = min(n, 5)
        rows = math.ceil(n / cols)
        fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 3.2 * rows + 0.6), dpi=110, squeeze=False)
        for ax, (env, by_algo) in zip(axes.flat, groups.items()):
            _plot_env(ax, env, by_algo)
        for ax in list(axes.flat)[n:]:
            ax.axis("off")
        handles = {}
        for ax in axes.flat:
            for h, l in zip(*ax.get_legend_handles_labels()):
                key = l.split(" (n=")[0]
                handles.setdefault(key, h)
        fig.legend(list(handles.values()), list(handles), loc="lower center", ncol=len(handles), fontsize=9)
        fig.tight_layout(rect=(0, 0.06, 1, 1))
        path = out / "curves.png"
        fig.savefig(path)
        plt.close(fig)
        written.append(path)
    return written


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)


def _fmt(mean: float, se: float, metric: str) -> str:
    if math.isnan(mean):
        return "–"
    if metric == "test_win_rate":
        return f"{100 * mean:.1f}% ± {100 * se:.1f}"
    return f"{mean:.2f} ± {se:.2f}"


def results(groups: dict) -> dict:
    out = {}
    for env, by_algo in groups.items():
        out[env] = {}
        for algo, runs in by_algo.items():
            finals = [(r.seed, final_value(r)) for r in runs]
            vals = [v for _, v in finals if v is not None]
            m, se = mean_se(vals)
            out[env][algo] = {"metric": runs[0].metric, "environment": runs[0].label, "mean": m, "se": se,
                              "n": len(vals),
                              "seeds": {str(s): v for s, v in finals},
                              "env_steps": [r.tests[-1]["env_steps"] if r.tests else None for r in runs]}
    return out


def robust(groups: dict, reps: int, seed: int, norm: dict[str, tuple[float, float]] | None = None,
           pairs: str = "all") -> dict:
    """The robust statistics (services/observe/robust_stats.py) of the runs' final values: each task's
    normalization and normalized scores, each task's IQM, and across the tasks on which every
    algorithm has a final value, IQM / mean / performance profiles / probability of improvement
    (pairs "all": every pair of algorithms; "first": the first algorithm, Dec-ADQN when it
    ran, against each other).
    An algorithm with more runs on some tasks than on others takes its lowest seeds, as many as
    its fewest on a task, so that its scores form a runs x tasks matrix."""
    from services.observe import robust_stats as S

    norm = norm or {}
    tasks, finals, norms = {}, {}, {}
    for task, by_algo in groups.items():
        first = next(iter(by_algo.values()))[0]
        vals = {a: [(r.seed, v) for r in runs if (v := final_value(r)) is not None] for a, runs in by_algo.items()}
        vals = {a: v for a, v in vals.items() if v}
        finals[task] = vals
        everything = [x for v in vals.values() for _, x in v]
        # The random policy is the same for the greedy and the ε-test columns.
        random_key = "random_" + first.metric.replace("test_eps_", "test_")
        measured = [r.summary.get(random_key) for runs in by_algo.values() for r in runs if r.summary]
        n = norms[task] = S.normalization(first.config.get("env", {}), first.metric, everything, norm.get(task),
                                          measured)
        values = {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in dataclasses.asdict(n).items()}
        tasks[task] = {"environment": first.label, "metric": first.metric, **values,
                       "normalized": {a: {str(sd): float(n.apply(x)) for sd, x in v} for a, v in vals.items()}}
    algos = _sorted_algos({a for v in finals.values() for a in v})
    common = [t for t in finals if finals[t] and all(a in finals[t] for a in algos)]
    left_out = {t: ("no final value" if not finals[t] else
                    "no final value of " + ", ".join(ALGO_NAMES.get(a, a) for a in algos if a not in finals[t]))
                for t in finals if t not in common}
    per_task = {t: S.per_task_iqm({a: [x for _, x in finals[t][a]] for a in finals[t]}, reps, seed)
                for t in finals if finals[t]}
    agg = None
    if common:
        mats, seeds_used = {}, {}
        for a in algos:
            n_runs = min(len(finals[t][a]) for t in common)
            cols = []
            for t in common:
                kept = sorted(finals[t][a])[:n_runs]
                seeds_used.setdefault(a, {})[t] = [sd for sd, _ in kept]
                cols.append(norms[t].apply([x for _, x in kept]))
            mats[a] = np.stack(cols, axis=1)
        chosen = [(x, y) for i, x in enumerate(algos) for y in algos[i + 1:] if pairs == "all" or i == 0]
        agg = S.aggregate(mats, common, reps, seed, chosen)
        agg["seeds_used"] = seeds_used
    return {"reps": reps, "seed": seed, "confidence": 0.95, "tasks": tasks, "aggregate": agg,
            "left_out": left_out, "per_task_iqm": per_task}


def param_counts(groups: dict) -> dict:
    """Per task and algorithm, the parameter table: from a run's param_counts.json (fused runs
    write it beside their checkpoint), else by building the networks (which imports JAX: slow
    to start, so only for runs without the file)."""
    out = {}
    for env, by_algo in groups.items():
        out[env] = {}
        for algo, runs in by_algo.items():
            saved = next((r.path / "param_counts.json" for r in runs if (r.path / "param_counts.json").exists()), None)
            if saved is not None:
                out[env][algo] = json.loads(saved.read_text())
                continue
            from decadqn_core import config as C
            from decadqn_core.networks.param_table import count_params

            out[env][algo] = count_params(C.from_dict(runs[0].config))
    return out


def _ci(v: dict, fmt=lambda x: f"{x:.3f}") -> str:
    return f"{fmt(v['value'])} [{fmt(v['ci'][0])}, {fmt(v['ci'][1])}]"


def _metric_fmt(metric: str):
    return (lambda x: f"{100 * x:.1f}%") if metric == "test_win_rate" else (lambda x: f"{x:.2f}")


def robust_markdown(rob: dict) -> list[str]:
    from services.observe.robust_stats import PROFILE_TAUS_SHOWN

    lines = ["## Robust statistics", "",
             "Final values (each run's last greedy test) normalized per task as "
             "(score − random) / (reference − random): 0 is a uniform random policy, 1 the reference "
             "(SMAX: win rate as it is; matrix games: random = mean payoff, reference = max payoff; "
             "OvercookedV2: random = the random policy's test return measured by the runs (random_test_return "
             "in their summaries), else 0 deliveries, reference = the best final score of any run of the task "
             "in this report; otherwise random as for OvercookedV2, else the lowest final score, and reference "
             "the highest). "
             "A task whose reference is not above its random value scores 0 throughout.", "",
             "| task | environment | metric | random (→ 0) | reference (→ 1) | random from | reference from |",
             "|---|---|---|---|---|---|---|"]
    for t, n in rob["tasks"].items():
        low, high = ("–" if v is None else f"{v:.4g}" for v in (n["random"], n["reference"]))
        lines.append(f"| {t} | {n['environment']} | {METRIC_LABEL[n['metric']]} | {low} | {high} | "
                     f"{n['random_source']} | {n['reference_source']} |")
    agg = rob["aggregate"]
    ci_text = (f"95% confidence intervals: percentile stratified bootstrap (runs resampled within each task), "
               f"{rob['reps']} resamples, seed {rob['seed']} (rliable).")
    lines.append("")
    if agg is None:
        lines += ["No task has a final value of every algorithm: nothing is aggregated across tasks.", ""]
    else:
        names = [ALGO_NAMES.get(a, a) for a in agg["iqm"]]
        lines += [f"### Across {len(agg['tasks'])} tasks ({', '.join(agg['tasks'])})", "",
                  "IQM: the interquartile mean, the mean of the middle 50% of all runs' normalized scores "
                  "pooled over the tasks (a 25% trimmed mean: robust to outlier runs, less noisy than the "
                  "median); the mean is given beside it. " + ci_text, ""]
        if rob["left_out"]:
            lines += ["Left out of the aggregate: " + "; ".join(f"{t} ({why})" for t, why in rob["left_out"].items())
                      + ".", ""]
        uneven = [ALGO_NAMES.get(a, a) for a, used in agg["seeds_used"].items()
                  if any(len(agg["seeds_used"][a][t]) < len(rob["tasks"][t]["normalized"][a]) for t in used)]
        if uneven:
            lines += [f"{', '.join(uneven)}: more runs on some tasks than others; the lowest seeds are used, "
                      "as many as on its task with the fewest.", ""]
        lines += ["| algorithm | runs per task | IQM [95% CI] | mean [95% CI] |", "|---|---|---|---|"]
        for a, name in zip(agg["iqm"], names):
            lines.append(f"| {name} | {agg['runs'][a]} | {_ci(agg['iqm'][a])} | {_ci(agg['mean'][a])} |")
        taus = agg["profile"]["tau"]
        idx = [taus.index(t) for t in PROFILE_TAUS_SHOWN]
        lines += ["", "### Performance profiles", "",
                  "The fraction of runs (over all tasks) whose normalized score is above τ, with 95% bands "
                  "(performance_profile.png draws τ from "
                  f"{taus[0]:.2f} to {taus[-1]:.2f}): a curve above another everywhere dominates it "
                  "stochastically.", "",
                  "| algorithm | " + " | ".join(f"τ = {t}" for t in PROFILE_TAUS_SHOWN) + " |",
                  "|---|" + "---|" * len(idx)]
        for a, name in zip(agg["iqm"], names):
            p = agg["profile"][a]
            lines.append(f"| {name} | " + " | ".join(
                f"{p['fraction'][i]:.2f} [{p['lower'][i]:.2f}, {p['upper'][i]:.2f}]" for i in idx) + " |")
        if agg["probability_of_improvement"]:
            lines += ["", "### Probability of improvement", "",
                      "P(X > Y): the probability that a run of X scores more than a run of Y on a task "
                      "(ties count half; the Mann-Whitney U statistic over runs × runs), averaged over the tasks; "
                      "0.5 is no difference, and a lower bound of the interval above 0.5 is a significant "
                      "improvement. " + ci_text, "",
                      "| X | Y | P(X > Y) [95% CI] |", "|---|---|---|"]
            for p in agg["probability_of_improvement"]:
                lines.append(f"| {ALGO_NAMES.get(p['x'], p['x'])} | {ALGO_NAMES.get(p['y'], p['y'])} | "
                             f"{_ci(p, lambda x: f'{x:.2f}')} |")
    if rob["per_task_iqm"]:
        algos = _sorted_algos({a for v in rob["per_task_iqm"].values() for a in v})
        lines += ["", "### Per task", "",
                  "IQM of each task's final values in its own metric (not normalized), over its runs. " + ci_text,
                  "", "| task | metric | " + " | ".join(ALGO_NAMES.get(a, a) for a in algos) + " |",
                  "|---|---|" + "---|" * len(algos)]
        for t, by_algo in rob["per_task_iqm"].items():
            metric = rob["tasks"][t]["metric"]
            cells = ["–" if a not in by_algo else f"{_ci(by_algo[a], _metric_fmt(metric))} (n={by_algo[a]['n']})"
                     for a in algos]
            lines.append(f"| {t} | {METRIC_LABEL[metric]} | " + " | ".join(cells) + " |")
    return lines + [""]


def markdown(res: dict, counts: dict, runs: list[Run], unfinished: list[Run], root: Path,
             rob: dict | None = None, include_unfinished: bool = False) -> str:
    algos = _sorted_algos({a for env in res.values() for a in env})
    extra = ""
    if unfinished:
        extra = (f" {len(unfinished)} unfinished, " + ("included with their last test so far"
                                                       if include_unfinished else "left out (listed under Runs)") + ".")
    lines = ["# Results", "",
             f"{len(runs)} finished runs.{extra} Final greedy test value (last test of each run), "
             "mean ± standard error over seeds; SMAX: win rate, otherwise episodic return. "
             "A task is an environment of the sweep (its directory).", "",
             "| task | environment | metric | " + " | ".join(ALGO_NAMES.get(a, a) for a in algos) + " |",
             "|---|---|---|" + "---|" * len(algos)]
    for env, by_algo in res.items():
        first = next(iter(by_algo.values()))
        metric = first["metric"]
        cells = []
        for a in algos:
            r = by_algo.get(a)
            cells.append("–" if r is None else f"{_fmt(r['mean'], r['se'], metric)} (n={r['n']})")
        lines.append(f"| {env} | {first['environment']} | {METRIC_LABEL[metric]} | " + " | ".join(cells) + " |")
    lines.append("")
    if rob is not None:
        lines += robust_markdown(rob)
    lines += ["## Parameters", "",
              "Per component, as the paper's Tables 2 and 3: one individual agent (each), and the "
              "centralized critic U (Dec-ADQN) or the mixer (QMIX, QPLEX); IQL and VDN have none.", "",
              "| task | algorithm | individual agent | critic / mixer |", "|---|---|---|---|"]
    for env, by_algo in counts.items():
        for algo, c in by_algo.items():
            critic = c["critic"].get("total", 0) if c["critic"] else 0
            lines.append(f"| {env} | {ALGO_NAMES.get(algo, algo)} | {c['agent']['total']:,} | {critic:,} |")
    drawn = [r for r in sorted(runs, key=lambda r: (r.environment, r.algorithm, r.seed))
             if (r.path / "render" / "episodes.gif").exists()]
    if drawn:
        # What `decadqn render RUN_DIR` drew of each final policy, beside the curves above.
        lines += ["", "## Final policies", "", "Greedy episodes of the saved final parameters "
                  "(`decadqn render RUN_DIR`), relative to the sweep directory.", ""]
        lines += [f"* {r.environment}, {ALGO_NAMES.get(r.algorithm, r.algorithm)}, seed {r.seed}: "
                  f"![final policy]({_rel(r.path / 'render' / 'episodes.gif', root)})" for r in drawn]
    lines += ["", "## Runs", "", "| task | algorithm | seed | state | env steps | final value | directory |",
              "|---|---|---|---|---|---|---|"]
    for r in sorted(runs + unfinished, key=lambda r: (r.environment, r.algorithm, r.seed)):
        fv = final_value(r)
        steps = r.tests[-1]["env_steps"] if r.tests else 0
        lines.append(f"| {r.environment} | {ALGO_NAMES.get(r.algorithm, r.algorithm)} | {r.seed} | "
                     f"{'finished' if r.finished else 'unfinished'} | {steps} | "
                     f"{'–' if fv is None else f'{fv:.4g}'} | {_rel(r.path, root)} |")
    return "\n".join(lines) + "\n"


def _rel(path: Path, root: Path) -> str:
    try:
        return str(path.relative_to(root))
    except ValueError:
        return str(path)


def report(root: str | Path, out: str | Path | None = None, include_unfinished: bool = False,
           reps: int = 2000, seed: int = 0, norm: dict[str, tuple[float, float]] | None = None,
           pairs: str = "all", metric: dict[str, str] | None = None) -> dict:
    """Write the report of the runs under root (see the module docstring); reps = 0 leaves
    out the robust statistics; `metric` maps a task to the test column it is reported by."""
    root = Path(root)
    out = Path(out) if out else root / "report"
    out.mkdir(parents=True, exist_ok=True)
    all_runs = [r for r in find_runs(root) if out.resolve() not in r.path.resolve().parents]
    finished = [r for r in all_runs if r.finished]
    unfinished = [r for r in all_runs if not r.finished]
    used = all_runs if include_unfinished else finished
    for r in all_runs:
        r.metric_key = (metric or {}).get(r.environment, "")
    groups = group(used)
    res = results(groups)
    counts = param_counts(groups)
    pngs = plot(groups, out)
    rob = None
    if reps > 0 and groups:
        from services.observe import robust_stats as S

        rob = robust(groups, reps, seed, norm, pairs)
        pngs += S.plot(rob["aggregate"], rob["per_task_iqm"], ALGO_NAMES, ALGO_COLORS, out)
    (out / "results.md").write_text(markdown(res, counts, finished, unfinished, root, rob, include_unfinished))
    (out / "results.json").write_text(json.dumps({"results": res, "robust": rob, "params": counts}, indent=2))
    return {"out": out, "pngs": pngs, "results": res, "robust": rob, "params": counts, "runs": len(used),
            "unfinished": len(unfinished)}


def _norm_arg(text: str) -> tuple[str, tuple[float, float]]:
    try:
        task, values = text.rsplit("=", 1)
        low, high = (float(x) for x in values.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected TASK=RANDOM:REFERENCE, e.g. cramped_room=0:240") from None
    return task, (low, high)


def _metric_arg(text: str) -> tuple[str, str]:
    task, sep, key = text.partition("=")
    if not sep or not task or key not in METRICS:
        raise argparse.ArgumentTypeError(f"expected TASK=KEY with KEY one of {', '.join(METRICS)}, got {text!r}")
    return task, key


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="decadqn report", description=__doc__.splitlines()[0])
    ap.add_argument("sweep_dir", help="a sweep directory (or any directory holding run directories)")
    ap.add_argument("--out", help="where to write (default SWEEP_DIR/report)")
    ap.add_argument("--include-unfinished", action="store_true",
                    help="also use runs without summary.json (their tests so far)")
    ap.add_argument("--reps", type=int, default=2000,
                    help="bootstrap resamples of the robust statistics (default 2000; 0 leaves them out)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the bootstrap (default 0)")
    ap.add_argument("--norm", type=_norm_arg, action="append", default=[], metavar="TASK=RANDOM:REFERENCE",
                    help="the scores that normalize to 0 and 1 on TASK, instead of the defaults (repeatable)")
    ap.add_argument("--metric", type=_metric_arg, action="append", default=[], metavar="TASK=KEY",
                    help="report TASK by another test column, e.g. cramped_room=test_eps_return (the ε-test "
                         f"of runs with train.test_eps > 0); one of {', '.join(METRICS)} (repeatable)")
    ap.add_argument("--marl-eval", dest="marl_eval", metavar="OUT.json",
                    help="also write the runs in marl-eval's JSON layout (services/observe/marl_eval.py), "
                         "checked against its rules")
    ap.add_argument("--pairs", choices=("all", "first"), default="all",
                    help="probability of improvement of every pair of algorithms (default), or only of the "
                         "first (Dec-ADQN) against each other: fewer bootstraps")
    args = ap.parse_args(sys.argv[1:] if argv is None else argv)
    if not Path(args.sweep_dir).is_dir():
        print(f"decadqn report: {args.sweep_dir}: not a directory", file=sys.stderr)
        return 2
    if args.reps < 0:
        print("decadqn report: --reps must be >= 0", file=sys.stderr)
        return 2
    r = report(args.sweep_dir, args.out, args.include_unfinished, args.reps, args.seed, dict(args.norm), args.pairs,
               dict(args.metric))
    if r["runs"] == 0:
        print(f"decadqn report: no finished runs under {args.sweep_dir} "
              f"({r['unfinished']} unfinished)", file=sys.stderr)
        return 1
    if args.marl_eval:
        from services.observe import marl_eval

        used = [run for run in find_runs(args.sweep_dir) if run.finished or args.include_unfinished]
        for run in used:
            run.metric_key = dict(args.metric).get(run.environment, "")
        doc, notes = marl_eval.export(used)
        Path(args.marl_eval).write_text(json.dumps(doc, indent=1))
        problems = {env: p for env, p in marl_eval.check(doc).items() if p}
        for note in notes:
            print(f"marl-eval: {note}")
        if problems:
            print(f"decadqn report: {args.marl_eval} breaks marl-eval's rules: {problems}", file=sys.stderr)
            return 1
        print(f"marl-eval: {args.marl_eval} ({len(used)} runs; valid for marl-eval)")
    print((r["out"] / "results.md").read_text())
    print(f"wrote {', '.join(str(p) for p in r['pngs'])}, {r['out'] / 'results.md'}, {r['out'] / 'results.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
