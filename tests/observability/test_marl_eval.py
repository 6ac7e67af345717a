"""decadqn report --marl-eval: a sweep in marl-eval's JSON layout, checked against its rules."""
from __future__ import annotations

import json

import pytest
from test_report import write_run

from services.cli import main as cli
from services.observe import marl_eval as M
from services.observe import report as R

pytestmark = pytest.mark.timeout(120)


def sweep(root, extra_test_for=None):
    for algo in ("dec_adqn", "vdn"):
        for seed in (0, 1):
            tests = [(0, 0.0), (1000, 0.25 + seed), (2000, 0.5 + seed)]
            if (algo, seed) == extra_test_for:
                tests.insert(2, (1500, 9.0))
            write_run(root / "3m" / algo / f"seed{seed}", "smoke/smax_3m", algo, seed, tests)
            write_run(root / "climb" / algo / f"seed{seed}", "smoke/matrix_climb", algo, seed, tests)
    # Train rows with a rate, so elapsed_time has something to add up.
    for curves in root.rglob("curves.jsonl"):
        rows = [json.loads(line) for line in curves.read_text().splitlines()]
        rows.insert(1, {"kind": "train", "env_steps": 2000, "grad_steps": 20, "env_steps_per_s": 100.0})
        curves.write_text("".join(json.dumps(r) + "\n" for r in rows))


def test_a_sweep_exports_in_marl_evals_layout_and_passes_its_rules(tmp_path):
    root = tmp_path / "sweep"
    sweep(root, extra_test_for=("vdn", 1))
    doc, notes = M.export(R.find_runs(root))
    assert set(doc) == {"smax", "matrix_game"}
    run = doc["smax"]["3m"]["dec_adqn"]["seed_1"]
    assert run["step_1"] == {"step_count": 1000, "elapsed_time": 0.0, "return": [0.0], "win_rate": [1.25]}
    assert run["absolute_metrics"] == {"elapsed_time": 20.0, "return": [0.0], "win_rate": [1.5]}
    assert sorted(doc["matrix_game"]["climb"]["vdn"]) == ["seed_0", "seed_1"]
    # The one run with an extra test: left out at that step so that every run has three.
    assert any("1 test rows" in n for n in notes)
    assert all(len(r) == 4 for e in doc.values() for t in e.values() for a in t.values() for r in a.values())
    assert M.check(doc) == {"smax": [], "matrix_game": []}


def test_the_checks_can_fail_on_each_rule():
    good = {"step_0": {"step_count": 0, "elapsed_time": 0.0, "return": [1.0]},
            "absolute_metrics": {"elapsed_time": 0.0, "return": [1.0]}}
    doc = {"env": {"a": {"x": {"s0": good, "s1": good}, "y": {"s0": good, "s1": good}},
                   "b": {"x": {"s0": good, "s1": good}, "y": {"s0": good, "s1": good}}}}
    assert M.check(doc) == {"env": []}
    fewer_runs = json.loads(json.dumps(doc))
    del fewer_runs["env"]["b"]["y"]["s1"]
    assert any("number of runs" in p for p in M.check(fewer_runs)["env"])
    other_algos = json.loads(json.dumps(doc))
    other_algos["env"]["b"]["z,w"] = other_algos["env"]["b"].pop("y")
    problems = M.check(other_algos)["env"]
    assert any("same algorithms" in p for p in problems) and any("comma" in p for p in problems)
    more_steps = json.loads(json.dumps(doc))
    more_steps["env"]["a"]["x"]["s0"]["step_1"] = dict(good["step_0"], step_count=5)
    assert any("number of steps" in p for p in M.check(more_steps)["env"])
    other_metric = json.loads(json.dumps(doc))
    other_metric["env"]["a"]["x"]["s0"]["step_0"]["win_rate"] = [0.0]
    assert any("same metrics" in p for p in M.check(other_metric)["env"])


def test_report_writes_the_marl_eval_file(tmp_path, capsys):
    root = tmp_path / "sweep"
    sweep(root)
    out = tmp_path / "marl_eval.json"
    assert cli(["report", str(root), "--reps", "0", "--marl-eval", str(out)]) == 0
    assert "valid for marl-eval" in capsys.readouterr().out
    doc = json.loads(out.read_text())
    assert M.check(doc) == {"smax": [], "matrix_game": []} and len(doc["smax"]["3m"]["vdn"]) == 2
