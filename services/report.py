"""`decadqn report SWEEP_DIR`: learning curves and tables of a sweep, from its run files.

    decadqn report runs/sweeps/ci [--out DIR] [--include-unfinished]

Reads every run directory under SWEEP_DIR (config.yaml + curves.jsonl; finished when
summary.json exists) and writes into DIR (default SWEEP_DIR/report):

* `<environment>.png`: greedy test return (SMAX: test win rate) against env steps, one
  line per algorithm, mean ± standard error over seeds (the paper's Figures 2 and 3), and
  `curves.png` with every environment side by side;
* `results.md`: final values, mean ± s.e. over seeds, per environment and algorithm, and
  the parameter counts per component (the paper's Tables 2 and 3);
* `results.json`: the same numbers, with every seed's value.

No Prometheus and no Ray: only the files the runs wrote.
"""
from __future__ import annotations

import argparse
import dataclasses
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
    environment: str
    algorithm: str
    seed: int
    finished: bool
    tests: list[dict]
    summary: dict | None

    @property
    def metric(self) -> str:
        return metric_for(self.config)


def metric_for(config: dict) -> str:
    """SMAX is reported by win rate, everything else by (sparse) episodic return."""
    return "test_win_rate" if config["env"]["name"] == "smax" else "test_return"


METRIC_LABEL = {"test_win_rate": "test win rate", "test_return": "test return"}


def find_runs(root: str | Path) -> list[Run]:
    from decadqn_core import config as C
    from decadqn_core.curves import env_label

    runs = []
    for cfg_path in sorted(Path(root).rglob("config.yaml")):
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
        runs.append(Run(d, raw, env_label(cfg), cfg.algo.name, cfg.train.seed, summary is not None, tests, summary))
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
            out[env][algo] = {"metric": runs[0].metric, "mean": m, "se": se, "n": len(vals),
                              "seeds": {str(s): v for s, v in finals},
                              "env_steps": [r.tests[-1]["env_steps"] if r.tests else None for r in runs]}
    return out


def param_counts(groups: dict) -> dict:
    from decadqn_core import config as C
    from decadqn_core.networks.param_table import count_params

    out = {}
    for env, by_algo in groups.items():
        out[env] = {algo: count_params(C.from_dict(runs[0].config)) for algo, runs in by_algo.items()}
    return out


def markdown(res: dict, counts: dict, runs: list[Run], unfinished: list[Run], root: Path) -> str:
    algos = _sorted_algos({a for env in res.values() for a in env})
    lines = ["# Results", "",
             f"{len(runs)} finished runs. Final greedy test value (last test of each run), "
             "mean ± standard error over seeds; SMAX: win rate, otherwise episodic return.", "",
             "| environment | metric | " + " | ".join(ALGO_NAMES.get(a, a) for a in algos) + " |",
             "|---|---|" + "---|" * len(algos)]
    for env, by_algo in res.items():
        metric = next(iter(by_algo.values()))["metric"]
        cells = []
        for a in algos:
            r = by_algo.get(a)
            cells.append("–" if r is None else f"{_fmt(r['mean'], r['se'], metric)} (n={r['n']})")
        lines.append(f"| {env} | {METRIC_LABEL[metric]} | " + " | ".join(cells) + " |")
    lines += ["", "## Parameters", "",
              "Per component, as the paper's Tables 2 and 3: one individual agent (each), and the "
              "centralized critic U (Dec-ADQN) or the mixer (QMIX, QPLEX); IQL and VDN have none.", "",
              "| environment | algorithm | individual agent | critic / mixer |", "|---|---|---|---|"]
    for env, by_algo in counts.items():
        for algo, c in by_algo.items():
            critic = c["critic"].get("total", 0) if c["critic"] else 0
            lines.append(f"| {env} | {ALGO_NAMES.get(algo, algo)} | {c['agent']['total']:,} | {critic:,} |")
    lines += ["", "## Runs", "", "| environment | algorithm | seed | state | env steps | final value | directory |",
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


def report(root: str | Path, out: str | Path | None = None, include_unfinished: bool = False) -> dict:
    root = Path(root)
    out = Path(out) if out else root / "report"
    out.mkdir(parents=True, exist_ok=True)
    all_runs = [r for r in find_runs(root) if out not in r.path.parents]
    finished = [r for r in all_runs if r.finished]
    unfinished = [r for r in all_runs if not r.finished]
    used = all_runs if include_unfinished else finished
    groups = group(used)
    res = results(groups)
    counts = param_counts(groups)
    pngs = plot(groups, out)
    (out / "results.md").write_text(markdown(res, counts, finished, unfinished, root))
    (out / "results.json").write_text(json.dumps({"results": res, "params": counts}, indent=2))
    return {"out": out, "pngs": pngs, "results": res, "params": counts, "runs": len(used),
            "unfinished": len(unfinished)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="decadqn report", description=__doc__.splitlines()[0])
    ap.add_argument("sweep_dir", help="a sweep directory (or any directory holding run directories)")
    ap.add_argument("--out", help="where to write (default SWEEP_DIR/report)")
    ap.add_argument("--include-unfinished", action="store_true",
                    help="also use runs without summary.json (their tests so far)")
    args = ap.parse_args(sys.argv[1:] if argv is None else argv)
    if not Path(args.sweep_dir).is_dir():
        print(f"decadqn report: {args.sweep_dir}: not a directory", file=sys.stderr)
        return 2
    r = report(args.sweep_dir, args.out, args.include_unfinished)
    if r["runs"] == 0:
        print(f"decadqn report: no finished runs under {args.sweep_dir} "
              f"({r['unfinished']} unfinished)", file=sys.stderr)
        return 1
    print((r["out"] / "results.md").read_text())
    print(f"wrote {', '.join(str(p) for p in r['pngs'])}, {r['out'] / 'results.md'}, {r['out'] / 'results.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
