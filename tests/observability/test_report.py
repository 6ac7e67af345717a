"""decadqn report: curves and tables of a sweep directory, from run files with known numbers."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
import yaml

from decadqn_core import config as C
from decadqn_core import presets
from decadqn_core.networks.param_table import count_params
from services.cli import main as cli
from services.observe import report as R

pytestmark = pytest.mark.timeout(120)


def write_run(path, preset, algo, seed, tests, finished=True):
    cfg = C.load(presets.resolve(preset), [f"algo.name={algo}", f"train.seed={seed}"])
    path.mkdir(parents=True)
    (path / "config.yaml").write_text(yaml.safe_dump(C.to_dict(cfg), sort_keys=False))
    rows = [{"kind": "train", "env_steps": 10, "grad_steps": 1, "train_return": -99.0}]
    metric = "test_win_rate" if cfg.env.name == "smax" else "test_return"
    rows += [{"kind": "test", "env_steps": s, "grad_steps": s // 10, metric: v,
              "test_return" if metric == "test_win_rate" else "test_win_rate": 0.0} for s, v in tests]
    (path / "curves.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    if finished:
        (path / "summary.json").write_text(json.dumps({"env_steps": tests[-1][0]}))
    return cfg


def test_report_of_a_sweep_directory(tmp_path):
    root = tmp_path / "sweep"
    finals = {("dec_adqn", 0): 4.0, ("dec_adqn", 1): 6.0, ("dec_adqn", 2): 11.0, ("vdn", 0): 2.0, ("vdn", 1): 3.0}
    for (algo, seed), final in finals.items():
        write_run(root / "climb" / algo / f"seed{seed}", "smoke/matrix_climb", algo, seed,
                  [(0, 0.0), (1000, final / 2), (2000, final)])
    # A run that has not finished is listed but left out of the numbers.
    write_run(root / "climb" / "vdn" / "seed2", "smoke/matrix_climb", "vdn", 2, [(0, 0.0), (1000, 100.0)],
              finished=False)
    smax_cfg = None
    for seed, (w0, w1) in enumerate([(0.0, 0.5), (0.25, 0.75)]):
        smax_cfg = write_run(root / "3m" / "qmix" / f"seed{seed}", "smoke/smax_3m", "qmix", seed,
                             [(0, w0), (5000, w1)])

    assert cli(["report", str(root), "--reps", "20"]) == 0
    out = root / "report"
    # Named by task (the sweep's environment directory), not by env kind.
    for name in ("climb.png", "3m.png", "curves.png", "iqm_per_task.png"):
        data = (out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000, name

    res = json.loads((out / "results.json").read_text())
    climb = res["results"]["climb"]
    vals = [4.0, 6.0, 11.0]
    assert climb["dec_adqn"]["mean"] == pytest.approx(7.0)
    assert climb["dec_adqn"]["se"] == pytest.approx(np.std(vals, ddof=1) / math.sqrt(3))
    assert climb["dec_adqn"]["n"] == 3 and climb["vdn"]["n"] == 2
    assert climb["vdn"]["mean"] == pytest.approx(2.5) and climb["vdn"]["se"] == pytest.approx(0.5)
    smax = res["results"]["3m"]["qmix"]
    assert smax["metric"] == "test_win_rate" and smax["mean"] == pytest.approx(0.625)

    md = (out / "results.md").read_text()
    assert "| climb | matrix_game | test return | 7.00 ± 2.08 (n=3) | 2.50 ± 0.50 (n=2) | – |" in md
    assert "| 3m | smax-3m | test win rate | – | – | 62.5% ± 12.5 (n=2) |" in md
    assert "| climb | VDN | 2 | unfinished | 1000 | 100 | climb/vdn/seed2 |" in md
    # No task has runs of all three algorithms: nothing across tasks, each task's IQM.
    assert "nothing is aggregated across tasks" in md and not (out / "iqm.png").exists()
    assert "| 3m | test win rate | – | – | 62.5% [50.0%, 75.0%] (n=2) |" in md
    assert "unfinished" in md and "100" not in md.split("## Runs")[0]
    counts = count_params(smax_cfg)
    assert f"| 3m | QMIX | {counts['agent']['total']:,} | {counts['critic']['total']:,} |" in md
    assert res["params"]["3m"]["qmix"]["agent"]["total"] == counts["agent"]["total"]


def test_curve_is_mean_and_standard_error_over_seeds_on_a_common_grid():
    def run(tests):
        return R.Run(path=None, config={"env": {"name": "matrix_game"}}, environment="e", algorithm="a", seed=0,
                     finished=True, tests=[{"env_steps": s, "test_return": v} for s, v in tests], summary={})
    # The second run tested at other steps and stopped earlier: the grid ends at 300.
    steps, mean, se = R.curve([run([(0, 0.0), (200, 2.0), (400, 4.0)]), run([(0, 2.0), (300, 5.0)])])
    assert steps.tolist() == [0, 200, 300]
    a = np.array([0.0, 2.0, 3.0])
    b = np.array([2.0, 2.0 + 3.0 * 200 / 300, 5.0])
    assert mean == pytest.approx((a + b) / 2)
    assert se == pytest.approx(np.abs(a - b) / 2)  # two values: sd/sqrt(2) = |a-b|/2


def test_report_fails_clearly_without_runs(tmp_path, capsys):
    assert cli(["report", str(tmp_path)]) == 1
    assert "no finished runs" in capsys.readouterr().err
    assert cli(["report", str(tmp_path / "missing")]) == 2


def test_report_counts_parameters_from_the_runs_files_without_importing_jax(tmp_path):
    import subprocess
    import sys

    from decadqn_core.networks.param_table import count_params

    root = tmp_path / "sweep"
    cfg = write_run(root / "climb" / "vdn" / "seed0", "smoke/matrix_climb", "vdn", 0, [(0, 0.0), (1000, 5.0)])
    counts = count_params(cfg)
    (root / "climb" / "vdn" / "seed0" / "param_counts.json").write_text(json.dumps(counts))
    probe = ("import json, sys; from services.observe import report as R; "
             f"r = R.report({str(root)!r}, reps=0); print(json.dumps(r['params'])); print('jax' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    params, jax_loaded = out.stdout.strip().splitlines()[-2:]
    assert json.loads(params) == {"climb": {"vdn": counts}} and jax_loaded == "False"


def test_report_shows_the_frames_render_drew_beside_the_curves(tmp_path):
    root = tmp_path / "sweep"
    write_run(root / "climb" / "vdn" / "seed0", "smoke/matrix_climb", "vdn", 0, [(0, 0.0), (1000, 5.0)])
    write_run(root / "climb" / "vdn" / "seed1", "smoke/matrix_climb", "vdn", 1, [(0, 0.0), (1000, 6.0)])
    gif = root / "climb" / "vdn" / "seed1" / "render" / "episodes.gif"
    gif.parent.mkdir()
    gif.write_bytes(b"GIF89a")
    R.report(root, reps=0)
    text = (root / "report" / "results.md").read_text()
    assert "## Final policies" in text
    assert "climb, VDN, seed 1: ![final policy](climb/vdn/seed1/render/episodes.gif)" in text
    assert "seed 0: ![" not in text
