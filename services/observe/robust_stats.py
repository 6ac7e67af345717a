"""Robust statistics of a sweep across its tasks (Agarwal et al. 2021, "Deep RL at the edge of the
statistical precipice"), computed with rliable: interquartile mean (IQM) with stratified-bootstrap
confidence intervals, performance profiles and probability of improvement.

Scores of different tasks are put on one scale before they are aggregated:

    normalized = (score - random) / (reference - random)

per task, with

* SMAX (test win rate): random = 0, reference = 1, so the normalized score is the win rate;
* matrix games (test return = the payoff of the greedy joint action): random = the mean payoff
  (a uniform random joint action), reference = the maximum payoff (the known optimum);
* OvercookedV2 / Overcooked (sparse test return, no known maximum): random = the uniform random
  policy's test return that the runs' summaries measured (random_test_return, the mean over
  the task's runs), or 0 (no delivery) where no summary has it; reference = the best final
  score of any run of that task in the report (so the best run scores 1);
* any other environment: random = the measured random_test_return as above, else the lowest
  final score of the task's runs; reference = the highest final score (min-max);
* `--norm TASK=RANDOM:REFERENCE` overrides both for one task.

When reference <= random (e.g. no Overcooked run ever delivered) the task's normalized scores
are all 0. The chosen values and where each came from are part of the report.

rliable's bootstrap resamples with NumPy's global generator (its random_state argument does not
reach the resampling), so every estimate here runs under `_seeded(seed)`, which seeds it and
restores its state afterwards: the same seed gives the same intervals.
"""
from __future__ import annotations

import contextlib
import dataclasses
import math
import warnings

import numpy as np

PROFILE_TAUS_SHOWN = (0.25, 0.5, 0.75, 0.95)


@dataclasses.dataclass
class Normalization:
    random: float
    reference: float
    random_source: str
    reference_source: str

    def apply(self, scores) -> np.ndarray:
        scores = np.asarray(scores, dtype=float)
        scale = self.reference - self.random
        if not scale > 0:
            return np.zeros_like(scores)
        return (scores - self.random) / scale


def normalization(env: dict, metric: str, finals: list[float], override: tuple[float, float] | None = None,
                  measured_random: list[float] | None = None) -> Normalization:
    """How one task's final scores are normalized (see the module docstring). `env` is the
    runs' env section, `finals` every final score of the task (all algorithms),
    `measured_random` the random policy's test value from each run's summary that has one."""
    if override is not None:
        return Normalization(override[0], override[1], "--norm", "--norm")
    name = env.get("name")
    if metric == "test_win_rate":
        return Normalization(0.0, 1.0, "0 (win rate)", "1 (win rate)")
    if name == "matrix_game" and env.get("payoff"):
        table = np.asarray(env["payoff"], dtype=float)
        return Normalization(float(table.mean()), float(table.max()), "mean payoff (uniform random joint action)",
                             "max payoff (optimum)")
    best = max(finals) if finals else math.nan
    measured = [float(v) for v in measured_random or [] if v is not None and math.isfinite(v)]
    if measured:
        low, low_source = float(np.mean(measured)), f"random policy's test (mean of {len(measured)} runs' summaries)"
    elif name in ("overcooked_v2", "overcooked"):
        low, low_source = 0.0, "0 (no delivery)"
    else:
        low, low_source = (min(finals) if finals else math.nan), "lowest final score in the report"
    return Normalization(low, best, low_source, "best final score in the report")


@contextlib.contextmanager
def _seeded(seed: int):
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        with warnings.catch_warnings():
            # Degenerate resamples (one run, equal scores) make arch and scipy warn about
            # zero variance or precision loss; the intervals are still the percentiles.
            warnings.simplefilter("ignore", RuntimeWarning)
            warnings.simplefilter("ignore", UserWarning)
            yield
    finally:
        np.random.set_state(state)


def _iqm_and_mean(scores: np.ndarray) -> np.ndarray:
    from rliable import metrics

    return np.array([metrics.aggregate_iqm(scores), metrics.aggregate_mean(scores)])


def _pair(x: str, y: str) -> str:
    return f"{x},{y}"


def interval(scores: dict[str, np.ndarray], func, reps: int, seed: int) -> tuple[dict, dict]:
    """rliable's point estimates and 95% stratified-bootstrap (percentile) intervals."""
    from rliable import library as rly

    with _seeded(seed):
        return rly.get_interval_estimates(scores, func, reps=reps, confidence_interval_size=0.95)


def aggregate(matrices: dict[str, np.ndarray], tasks: list[str], reps: int, seed: int,
              pairs: list[tuple[str, str]]) -> dict:
    """Across tasks, from one (runs x tasks) matrix of normalized final scores per algorithm:
    IQM and mean with 95% CIs, the performance profile (fraction of runs with a normalized
    score above tau) with 95% bands, and P(X > Y) for the given pairs with 95% CIs."""
    from rliable import library as rly
    from rliable import metrics

    point, ci = interval(matrices, _iqm_and_mean, reps, seed)
    lo = min(0.0, min(float(m.min()) for m in matrices.values()))
    hi = max(1.0, max(float(m.max()) for m in matrices.values()))
    taus = np.unique(np.concatenate([np.linspace(lo, hi, 81), PROFILE_TAUS_SHOWN]))
    with _seeded(seed + 1):
        profiles, profile_cis = rly.create_performance_profile(matrices, taus, reps=reps)
    poi_point, poi_ci = interval({_pair(x, y): (matrices[x], matrices[y]) for x, y in pairs},
                                 metrics.probability_of_improvement, reps, seed + 2) if pairs else ({}, {})
    return {
        "tasks": tasks,
        "runs": {a: int(m.shape[0]) for a, m in matrices.items()},
        "iqm": {a: {"value": float(point[a][0]), "ci": [float(ci[a][0][0]), float(ci[a][1][0])]} for a in matrices},
        "mean": {a: {"value": float(point[a][1]), "ci": [float(ci[a][0][1]), float(ci[a][1][1])]} for a in matrices},
        "profile": {"tau": taus.tolist(),
                    **{a: {"fraction": profiles[a].tolist(), "lower": profile_cis[a][0].tolist(),
                           "upper": profile_cis[a][1].tolist()} for a in matrices}},
        "probability_of_improvement": [
            {"x": x, "y": y, "value": float(poi_point[_pair(x, y)]),
             "ci": [float(v) for v in np.ravel(poi_ci[_pair(x, y)])]} for x, y in pairs],
    }


def per_task_iqm(scores: dict[str, np.ndarray], reps: int, seed: int) -> dict:
    """One task: IQM over its runs, per algorithm, with a 95% bootstrap CI (scores: 1-D per algorithm)."""
    from rliable import metrics

    point, ci = interval({a: np.asarray(v, float).reshape(-1, 1) for a, v in scores.items()},
                         lambda s: np.array([metrics.aggregate_iqm(s)]), reps, seed)
    return {a: {"value": float(point[a][0]), "ci": [float(ci[a][0][0]), float(ci[a][1][0])],
                "n": int(np.size(scores[a]))} for a in scores}



def plot(agg: dict | None, per_task: dict, names: dict, colors: dict, out) -> list:
    """iqm.png (aggregate IQM and mean with CIs), performance_profile.png and
    probability_of_improvement.png when there is an aggregate, and iqm_per_task.png;
    drawn with rliable's plot_utils."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from rliable import plot_utils

    written = []

    def save(fig, name):
        path = out / name
        fig.savefig(path, bbox_inches="tight", dpi=110)
        plt.close(fig)
        written.append(path)

    def name(a):
        return names.get(a, a)

    def below(n_rows):
        # plot_interval_estimates puts its x label at a figure fraction: under the tick labels.
        return {"row_height": 0.45, "xlabel_y_coordinate": -0.55 / (0.45 * n_rows)}

    if agg:
        algos = list(agg["iqm"])
        color = {name(a): colors.get(a, "#555555") for a in algos}
        point = {name(a): np.array([agg["iqm"][a]["value"], agg["mean"][a]["value"]]) for a in algos}
        ci = {name(a): np.array([[agg["iqm"][a]["ci"][0], agg["mean"][a]["ci"][0]],
                                 [agg["iqm"][a]["ci"][1], agg["mean"][a]["ci"][1]]]) for a in algos}
        fig, _ = plot_utils.plot_interval_estimates(point, ci, metric_names=["IQM", "Mean"],
                                                    algorithms=[name(a) for a in algos], colors=color,
                                                    xlabel=f"normalized final score ({len(agg['tasks'])} tasks)",
                                                    **below(len(algos)))
        save(fig, "iqm.png")

        prof = agg["profile"]
        fig, ax = plt.subplots(figsize=(6, 3.8))
        plot_utils.plot_performance_profiles(
            {name(a): np.asarray(prof[a]["fraction"]) for a in algos}, np.asarray(prof["tau"]),
            performance_profile_cis={name(a): np.array([prof[a]["lower"], prof[a]["upper"]]) for a in algos},
            colors=color, ax=ax, xlabel=r"normalized final score $\tau$", ylabel=r"fraction of runs > $\tau$",
            labelsize="large", ticklabelsize="large")
        ax.legend(loc="upper right", fontsize="small")
        save(fig, "performance_profile.png")

        pois = agg["probability_of_improvement"]
        if pois:
            est = {f"{name(p['x'])},{name(p['y'])}": p["value"] for p in pois}
            cis = {f"{name(p['x'])},{name(p['y'])}": np.array(p["ci"]) for p in pois}
            fig, ax = plt.subplots(figsize=(4.5, 0.5 * len(pois) + 1.2))
            plot_utils.plot_probability_of_improvement(
                est, cis, ax=ax, colors=[colors.get(p["x"], "#555555") for p in pois],
                xticks=[0, 0.25, 0.5, 0.75, 1], labelsize="large", ticklabelsize="large")
            save(fig, "probability_of_improvement.png")

    tasks = list(per_task)
    if tasks:
        algos = []
        for by_algo in per_task.values():
            algos += [a for a in by_algo if a not in algos]
        nan2 = [math.nan, math.nan]
        point = {name(a): np.array([per_task[t].get(a, {}).get("value", math.nan) for t in tasks]) for a in algos}
        ci = {name(a): np.array([[per_task[t].get(a, {}).get("ci", nan2)[i] for t in tasks] for i in (0, 1)])
              for a in algos}
        fig, _ = plot_utils.plot_interval_estimates(point, ci, metric_names=tasks, algorithms=list(point),
                                                    colors={name(a): colors.get(a, "#555555") for a in algos},
                                                    xlabel="IQM of the final score (each task's metric)",
                                                    **below(len(algos)))
        save(fig, "iqm_per_task.png")
    return written
