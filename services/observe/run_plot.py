"""curves.png of one run: what `decadqn train` shows at its end, beside the curves file.

Panels from curves.jsonl: the training episodes' return (ε-greedy, sparse and shaped), the
tests' return (and on SMAX their win rate), greedy and, with train.test_eps, ε-greedy,
with the random policy's value under the same test episodes as a dashed line, so
"learned" reads against a baseline.
"""
from __future__ import annotations

import json
from pathlib import Path

from decadqn_core.curves import RunDir


def plot_run(run_path: str | Path, out: str | Path | None = None) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import yaml

    run_path = Path(run_path)
    rows = RunDir(run_path).read_curves()
    summary_file = run_path / "summary.json"
    summary = json.loads(summary_file.read_text()) if summary_file.exists() else {}
    config_file = run_path / "config.yaml"
    config = yaml.safe_load(config_file.read_text()) if config_file.exists() else None
    env_name = (config or {}).get("env", {}).get("name")
    train = [r for r in rows if r.get("kind") == "train" and "train_return" in r]
    tests = sorted((r for r in rows if r.get("kind") == "test"), key=lambda r: r["env_steps"])
    metrics = [("test_return", "return")] + ([("test_win_rate", "win rate")] if env_name == "smax" else [])

    fig, axes = plt.subplots(1, 1 + len(metrics), figsize=(5 * (1 + len(metrics)), 3.6))
    ax_train = axes[0]
    if train:
        steps = [r["env_steps"] for r in train]
        ax_train.plot(steps, [r["train_return"] for r in train], label="return")
        if any(r.get("train_shaped_return") for r in train):
            ax_train.plot(steps, [r["train_shaped_return"] for r in train], label="shaped return", alpha=0.7)
        ax_train.legend(fontsize=8)
    ax_train.set(title="training episodes (ε-greedy)", xlabel="env steps", ylabel="return per episode")
    for ax, (key, name) in zip(axes[1:], metrics):
        if tests:
            ax.plot([r["env_steps"] for r in tests], [r.get(key, 0.0) for r in tests], marker="o", label="greedy")
            eps_key = key.replace("test_", "test_eps_")
            eps_rows = [r for r in tests if eps_key in r]
            if eps_rows:
                ax.plot([r["env_steps"] for r in eps_rows], [r[eps_key] for r in eps_rows], marker="s",
                        label=f"ε-greedy (ε={summary.get('test_eps', '?')})")
        if summary.get("random_" + key) is not None:
            ax.axhline(summary["random_" + key], color="k", linestyle="--", linewidth=1, label="random policy")
        ax.set(title=f"test {name}", xlabel="env steps", ylabel=name)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
    fig.suptitle(run_path.name, fontsize=9)
    fig.tight_layout()
    out = Path(out) if out is not None else run_path / "curves.png"
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


def headline(summary: dict, smax: bool) -> str:
    """The end of `decadqn train`: the learned result beside the random policy's under the
    same test episodes (SMAX: win rate and return)."""
    keys = [("test_win_rate", "win rate"), ("test_return", "return")] if smax else [("test_return", "return")]
    learned = ", ".join(f"{name} {_fmt(summary.get('final_' + k))}" for k, name in keys)
    text = f"final greedy test {learned}"
    if summary.get("final_test_eps_return") is not None:
        text += f"; ε-greedy test (ε={summary.get('test_eps')}) return {_fmt(summary['final_test_eps_return'])}"
    if any(summary.get("random_" + k) is not None for k, _ in keys):
        rand = ", ".join(f"{name} {_fmt(summary.get('random_' + k))}" for k, name in keys)
        text += f" | random policy: {rand} (same test episodes)"
        learned_ret, random_ret = summary.get("final_test_return"), summary.get("random_test_return")
        if learned_ret is not None and random_ret is not None and learned_ret < random_ret:
            # Said, not left to the reader: a short run's greedy policy often stands still.
            text += (" -- below the random policy: too few updates to learn this task yet "
                     f"({summary.get('grad_steps', 'n/a')} gradient steps); a longer run, or a preset "
                     "meant to learn (configs/smoke/demo_smax_3m.yaml on SMAX), gets past it")
    return text


def _fmt(v) -> str:
    return "n/a" if v is None else f"{v:.3g}"


def finish(run_path: str | Path, summary: dict, smax: bool) -> list[str]:
    """The lines `decadqn train` ends with, after drawing curves.png (a failed plot is
    reported, never fatal: the run's files are already written)."""
    lines = [headline(summary, smax)]
    try:
        lines.append(f"plot: {plot_run(run_path)}")
    except Exception as err:  # noqa: BLE001 - a plot must not fail a finished run
        lines.append(f"plot: not drawn ({type(err).__name__}: {err})")
    return lines
