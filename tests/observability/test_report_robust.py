"""decadqn report's robust statistics (rliable) on a synthetic sweep whose answers are known.

Two tasks, both matrix games of the same env kind (climb and penalty; the SMAX and
OvercookedV2 normalizations are tested on their own, without the cost of those environments),
three algorithms whose normalized final scores are drawn from chosen distributions, 8 seeds
each: Dec-ADQN ~ U(0.6, 1.0) (true IQM 0.8), VDN and IQL both ~ U(0, 0.4) (true IQM 0.2).
Dec-ADQN beats every VDN/IQL run, so P(Dec-ADQN > VDN) = 1; VDN and IQL are the same
distribution, so P(VDN > IQL) is near 0.5.
"""
from __future__ import annotations

import json

import numpy as np
import pytest
import yaml

from decadqn_core import config as C
from decadqn_core import presets
from decadqn_core.networks import param_table
from services.cli import main as cli
from services.observe import report as R
from services.observe import robust_stats as S

pytestmark = pytest.mark.timeout(120)

PENALTY = [[10, 0, -100], [0, 2, 0], [-100, 0, 10]]
CLIMB = [[11, -30, 0], [-30, 7, 6], [0, 0, 5]]
TASKS = {  # task -> (preset, overrides, random, reference)
    "climb": ("smoke/matrix_climb", [], np.mean(CLIMB), 11.0),
    "penalty": ("smoke/matrix_climb", [f"env.payoff={json.dumps(PENALTY)}"], np.mean(PENALTY), 10.0),
}
DISTS = {"dec_adqn": (0.6, 1.0), "vdn": (0.0, 0.4), "iql": (0.0, 0.4)}
SEEDS = 8
REPS = 100


def write_sweep(root, draw_seed=0, seeds=SEEDS):
    """SWEEP/<task>/<algo>/seed<k> as a sweep writes them; returns the normalized finals
    {algo: (seeds x tasks) array, columns in TASKS order}."""
    rng = np.random.default_rng(draw_seed)
    norm = {}
    for ti, (task, (preset, overrides, low, high)) in enumerate(TASKS.items()):
        for algo, (a, b) in DISTS.items():
            cfg = C.to_dict(C.load(presets.resolve(preset), [f"algo.name={algo}", *overrides]))
            metric = "test_win_rate" if cfg["env"]["name"] == "smax" else "test_return"
            for seed in range(seeds):
                x = rng.uniform(a, b)
                norm.setdefault(algo, np.zeros((seeds, len(TASKS))))[seed, ti] = x
                d = root / task / algo / f"seed{seed}"
                d.mkdir(parents=True)
                cfg["train"]["seed"] = seed
                (d / "config.yaml").write_text(yaml.safe_dump(cfg, sort_keys=False))
                final = low + x * (high - low)
                rows = [{"kind": "test", "env_steps": s, "grad_steps": s // 10, metric: v}
                        for s, v in ((0, low), (1000, final))]
                (d / "curves.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
                (d / "summary.json").write_text(json.dumps({"env_steps": 1000}))
    return norm


@pytest.fixture(scope="module")
def swept(tmp_path_factory):
    root = tmp_path_factory.mktemp("robust") / "sweep"
    norm = write_sweep(root)
    out = root / "report"
    with pytest.MonkeyPatch.context() as mp:
        # Parameter counts are test_report.py's; here they would only cost JAX traces.
        mp.setattr(param_table, "count_params", lambda cfg: {"agent": {"total": 1}, "critic": {}})
        assert cli(["report", str(root), "--reps", str(REPS), "--seed", "1"]) == 0
    return root, out, norm, json.loads((out / "results.json").read_text())


def test_tasks_of_one_env_kind_stay_separate_and_name_everything(swept):
    root, out, _, res = swept
    assert set(res["results"]) == {"climb", "penalty"}
    assert res["results"]["climb"]["vdn"]["environment"] == "matrix_game"
    assert res["results"]["penalty"]["vdn"]["environment"] == "matrix_game"
    for name in ("climb.png", "penalty.png", "curves.png", "iqm.png", "performance_profile.png",
                 "probability_of_improvement.png", "iqm_per_task.png"):
        data = (out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000, name
    assert not (out / "matrix_game.png").exists()
    md = (out / "results.md").read_text()
    assert "| climb | matrix_game | test return |" in md and "| penalty | matrix_game | test return |" in md
    assert "| climb | matrix_game | test return | -3.444 | 11 | mean payoff" in md
    assert "| penalty | matrix_game | test return | -19.78 | 10 | mean payoff" in md
    assert "| penalty | VDN | 3 | finished | 1000 |" in md


def test_normalization_recovers_the_drawn_scores(swept):
    _, _, norm, res = swept
    tasks = res["robust"]["tasks"]
    assert tasks["climb"]["random"] == pytest.approx(-31 / 9) and tasks["climb"]["reference"] == 11
    assert tasks["penalty"]["random"] == pytest.approx(-178 / 9) and tasks["penalty"]["reference"] == 10
    for ti, task in enumerate(TASKS):
        for algo in DISTS:
            got = [tasks[task]["normalized"][algo][str(s)] for s in range(SEEDS)]
            assert got == pytest.approx(norm[algo][:, ti].tolist())


def test_iqm_is_the_interquartile_mean_of_the_pooled_scores_and_its_ci_covers_the_truth(swept):
    _, _, norm, res = swept
    agg = res["robust"]["aggregate"]
    assert agg["tasks"] == ["climb", "penalty"] and agg["runs"] == {"dec_adqn": 8, "iql": 8, "vdn": 8}
    for algo, (a, b) in DISTS.items():
        pooled = np.sort(norm[algo].ravel())  # 16 scores: the middle 8
        assert agg["iqm"][algo]["value"] == pytest.approx(pooled[4:12].mean())
        assert agg["mean"][algo]["value"] == pytest.approx(pooled.mean())
        lo, hi = agg["iqm"][algo]["ci"]
        true_iqm = (a + b) / 2  # U(a, b) is symmetric: the IQM is its mean
        assert lo < true_iqm < hi and lo <= agg["iqm"][algo]["value"] <= hi
        # The IQM of 16 draws from U(a, b) has a standard error of about 0.035.
        assert 0.05 < hi - lo < 0.3


def test_probability_of_improvement_of_a_dominating_and_of_an_identical_distribution(swept):
    _, _, _, res = swept
    poi = {(p["x"], p["y"]): p for p in res["robust"]["aggregate"]["probability_of_improvement"]}
    assert set(poi) == {("dec_adqn", "iql"), ("dec_adqn", "vdn"), ("iql", "vdn")}
    for y in ("iql", "vdn"):
        assert poi[("dec_adqn", y)]["value"] == 1.0 and poi[("dec_adqn", y)]["ci"] == [1.0, 1.0]
    same = poi[("iql", "vdn")]
    assert abs(same["value"] - 0.5) < 0.15 and same["ci"][0] < 0.5 < same["ci"][1]
    md = (swept[1] / "results.md").read_text()
    assert "| Dec-ADQN | VDN | 1.00 [1.00, 1.00] |" in md


def test_performance_profile_is_the_fraction_of_runs_above_tau(swept):
    _, _, norm, res = swept
    prof = res["robust"]["aggregate"]["profile"]
    for tau in (0.25, 0.5, 0.75, 0.95):
        i = prof["tau"].index(tau)
        for algo in DISTS:
            frac = np.mean(norm[algo] > tau)
            assert prof[algo]["fraction"][i] == pytest.approx(frac)
            assert prof[algo]["lower"][i] <= frac + 1e-9 and frac - 1e-9 <= prof[algo]["upper"][i]
    i = prof["tau"].index(0.5)
    assert prof["dec_adqn"]["fraction"][i] == 1.0 and prof["vdn"]["fraction"][i] == 0.0
    assert prof["tau"][0] == 0.0 and prof["tau"][-1] == 1.0


def test_per_task_iqm_in_the_task_metric(swept):
    _, _, norm, res = swept
    per = res["robust"]["per_task_iqm"]
    for ti, (task, (_, _, low, high)) in enumerate(TASKS.items()):
        raw = np.sort(low + norm["dec_adqn"][:, ti] * (high - low))
        assert per[task]["dec_adqn"]["value"] == pytest.approx(raw[2:6].mean()) and per[task]["dec_adqn"]["n"] == 8
        lo, hi = per[task]["dec_adqn"]["ci"]
        assert raw[0] <= lo <= per[task]["dec_adqn"]["value"] <= hi <= raw[-1]


def test_same_seed_same_intervals_and_uneven_seeds(tmp_path):
    # Fewer, uneven runs and no files beyond what robust() reads: two calls, same numbers.
    root = tmp_path / "sweep"
    write_sweep(root, draw_seed=5, seeds=3)
    (root / "climb" / "vdn" / "seed2" / "summary.json").unlink()  # unfinished: left out
    groups = R.group([r for r in R.find_runs(root) if r.finished])
    a, b = R.robust(groups, 20, 7), R.robust(groups, 20, 7)
    assert a["aggregate"] == b["aggregate"] and a["per_task_iqm"] == b["per_task_iqm"]
    # VDN has 2 runs on climb and 3 elsewhere: seeds 0 and 1 of every task.
    assert a["aggregate"]["runs"]["vdn"] == 2 and a["aggregate"]["runs"]["dec_adqn"] == 3
    assert a["aggregate"]["seeds_used"]["vdn"]["penalty"] == [0, 1]
    assert a["per_task_iqm"]["penalty"]["vdn"]["n"] == 3
    md = "\n".join(R.robust_markdown(a))
    assert "VDN: more runs on some tasks than others; the lowest seeds are used" in md
    # --include-unfinished: the unfinished run's last test counts, VDN has 3 runs everywhere.
    everything = R.robust(R.group(R.find_runs(root)), 20, 7)
    assert everything["per_task_iqm"]["climb"]["vdn"]["n"] == 3 and everything["aggregate"]["runs"]["vdn"] == 3
    first = R.robust(groups, 20, 7, pairs="first")["aggregate"]["probability_of_improvement"]
    assert [(p["x"], p["y"]) for p in first] == [("dec_adqn", "iql"), ("dec_adqn", "vdn")]


def test_normalization_rules():
    over = S.normalization({"name": "overcooked_v2"}, "test_return", [0.0, 3.0, 12.0])
    assert (over.random, over.reference) == (0.0, 12.0) and "best final score" in over.reference_source
    assert over.apply([6.0, 12.0]).tolist() == [0.5, 1.0]
    assert S.normalization({"name": "overcooked_v2"}, "test_return", [0.0, 0.0]).apply([0.0]).tolist() == [0.0]
    other = S.normalization({"name": "dpomdp"}, "test_return", [2.0, 4.0, 6.0])
    assert (other.random, other.reference) == (2.0, 6.0)
    smax = S.normalization({"name": "smax"}, "test_win_rate", [0.1])
    assert smax.apply([0.3]).tolist() == pytest.approx([0.3])
    assert (S.normalization({"name": "overcooked_v2"}, "test_return", [5.0], (0.0, 20.0)).reference) == 20.0
    # The random policy's test return that the summaries measured, where they have one.
    measured = S.normalization({"name": "dpomdp"}, "test_return", [2.0, 6.0], None, [1.0, 3.0, None])
    assert (measured.random, measured.reference) == (2.0, 6.0) and "random policy" in measured.random_source
    # SMAX stays the win rate; a matrix game keeps its exact uniform-random value.
    assert S.normalization({"name": "smax"}, "test_win_rate", [0.5], None, [0.2]).random == 0.0
    climb = S.normalization({"name": "matrix_game", "payoff": CLIMB}, "test_return", [11.0], None, [-5.0])
    assert climb.random == pytest.approx(-31 / 9)


def test_task_names_outside_a_sweep_layout_and_from_a_sweep_summary(tmp_path):
    def run_dir(path, payoff):
        cfg = C.to_dict(C.load(presets.resolve("smoke/matrix_climb"), [f"env.payoff={json.dumps(payoff)}"]))
        path.mkdir(parents=True)
        (path / "config.yaml").write_text(yaml.safe_dump(cfg, sort_keys=False))
        (path / "curves.jsonl").write_text(json.dumps({"kind": "test", "env_steps": 1, "test_return": 1.0}) + "\n")

    # `decadqn train` directories: the env label, a hash where two env sections share it.
    run_dir(tmp_path / "loose" / "smoke-dec_adqn-matrix_game-s0-fused-1", CLIMB)
    run_dir(tmp_path / "loose" / "smoke-dec_adqn-matrix_game-s0-fused-2", PENALTY)
    names = {r.environment for r in R.find_runs(tmp_path / "loose")}
    assert len(names) == 2 and all(n.startswith("matrix_game-") for n in names)
    run_dir(tmp_path / "one" / "smoke-dec_adqn-matrix_game-s0-fused-1", CLIMB)
    assert [r.environment for r in R.find_runs(tmp_path / "one")] == ["matrix_game"]
    # A sweep inside the report's directory: its path prefixes the task; its summary names it.
    run_dir(tmp_path / "all" / "ci" / "climb" / "dec_adqn" / "seed0", CLIMB)
    run_dir(tmp_path / "all" / "other" / "odd-dir", PENALTY)
    (tmp_path / "all" / "other" / "sweep_summary.json").write_text(json.dumps(
        {"runs": [{"key": "odd-dir", "environment": "penalty"}]}))
    assert sorted(r.environment for r in R.find_runs(tmp_path / "all")) == ["ci/climb", "other/penalty"]
    # Run from inside a sweep's task directory: the directory names the task.
    assert [r.environment for r in R.find_runs(tmp_path / "all" / "ci" / "climb")] == ["climb"]


def test_a_task_reported_by_its_eps_test(tmp_path):
    """--metric TASK=test_eps_return reports that task by the ε-test column its runs logged
    (train.test_eps > 0), labelled as such; the others keep the greedy test; a bad key is refused."""
    root = tmp_path / "sweep"
    write_sweep(root, seeds=2)
    for d in (root / "climb").glob("*/seed*"):
        rows = [json.loads(line) for line in (d / "curves.jsonl").read_text().splitlines()]
        for r in rows:
            r["test_eps_return"] = r["test_return"] + 1.0
        (d / "curves.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    greedy = {a: R.results(R.group(R.find_runs(root)))["climb"][a]["mean"] for a in DISTS}
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(param_table, "count_params", lambda cfg: {"agent": {"total": 1}, "critic": {}})
        r = R.report(root, tmp_path / "rep", reps=0, metric={"climb": "test_eps_return"})
    for algo in DISTS:
        assert r["results"]["climb"][algo]["metric"] == "test_eps_return"
        assert r["results"]["climb"][algo]["mean"] == pytest.approx(greedy[algo] + 1.0)
        assert r["results"]["penalty"][algo]["metric"] == "test_return"
    assert "| climb | matrix_game | ε-test return |" in (tmp_path / "rep" / "results.md").read_text()
    with pytest.raises(SystemExit):
        R.main([str(root), "--metric", "climb=loss"])
