"""curves.png of one run: what `decadqn train` shows at its end, beside the curves file.

Two panels from curves.jsonl: the training episodes' return (ε-greedy, sparse and shaped)
and the tests' return (SMAX: win rate), with the random policy's value under the same test
protocol as a dashed line when the summary has one, so "learned" reads against a baseline.
"""
from __future__ import annotations

import json
from pathlib import Path


def _rows(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def plot_run(run_path: str | Path, out: str | Path | None = None) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    run_path = Path(run_path)
    rows = _rows(run_path / "curves.jsonl")
    summary_file = run_path / "summary.json"
    summary = json.loads(summary_file.read_text()) if summary_file.exists() else {}
    train = [r for r in rows if r.get("kind") == "train" and "train_return" in r]
    tests = sorted((r for r in rows if r.get("kind") == "test"), key=lambda r: r["env_steps"])
    smax = any(r.get("test_win_rate") for r in tests) or "win" in str(summary.get("test_metric", ""))
    metric, label = ("test_win_rate", "test win rate") if smax else ("test_return", "test return")

    fig, (ax_train, ax_test) = plt.subplots(1, 2, figsize=(10, 3.6))
    if train:
        steps = [r["env_steps"] for r in train]
        ax_train.plot(steps, [r["train_return"] for r in train], label="return")
        if any(r.get("train_shaped_return") for r in train):
            ax_train.plot(steps, [r["train_shaped_return"] for r in train], label="shaped return", alpha=0.7)
        ax_train.legend(fontsize=8)
    ax_train.set(title="training episodes (ε-greedy)", xlabel="env steps", ylabel="return per episode")
    if tests:
        ax_test.plot([r["env_steps"] for r in tests], [r.get(metric, 0.0) for r in tests], marker="o",
                     label=f"greedy {label}")
        if any("test_eps_return" in r for r in tests):
            eps = summary.get("test_eps")
            ax_test.plot([r["env_steps"] for r in tests if "test_eps_return" in r],
                         [r["test_eps_return"] for r in tests if "test_eps_return" in r], marker="s",
                         label=f"ε-test return (ε={eps})" if eps is not None else "ε-test return")
    random_value = summary.get("random_test_win_rate" if smax else "random_test_return")
    if random_value is not None:
        ax_test.axhline(random_value, color="k", linestyle="--", linewidth=1, label="random policy")
    ax_test.set(title="tests", xlabel="env steps", ylabel=label)
    ax_test.legend(fontsize=8)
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
