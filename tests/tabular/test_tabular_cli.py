import json

import pytest
from tabular_testutils import DPOMDP

from decadqn_core.tabular.cli import main
from services.cli import main as decadqn


def run_json(capsys, argv):
    assert main(argv + ["--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_json_report_on_dectiger(capsys):
    out = run_json(capsys, [str(DPOMDP / "dectiger.dpomdp"), "--horizon", "2", "--restarts", "30", "--seed", "1"])
    assert out["best_value"] == pytest.approx(-4.0, abs=1e-9)
    assert len(out["values"]) == 30 and len(out["iterations"]) == 30
    assert out["certified"] is True and out["certified_runs"] == 30
    assert sum(vc["count"] for vc in out["value_counts"]) == 30
    assert out["discount"] == 1.0 and out["horizon"] == 2


def test_discount_override_and_dispatch_through_decadqn(capsys):
    argv = ["tabular", str(DPOMDP / "dectiger.dpomdp"), "--horizon", "2", "--discount", "0.9",
            "--restarts", "40", "--json"]
    assert decadqn(argv) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["best_value"] == pytest.approx(-3.8, abs=1e-9) and out["discount"] == 0.9


def test_text_report(capsys):
    assert main([str(DPOMDP / "broadcastChannel.dpomdp"), "--horizon", "3", "--restarts", "10",
                 "--show-policy"]) == 0
    text = capsys.readouterr().out
    assert "best value:" in text and "certified person-by-person optimal: 10/10" in text
    assert "converged values:" in text and "iterations per restart" in text and "send" in text


def test_matrix_game_yaml(tmp_path, capsys):
    game = tmp_path / "climb.yaml"
    game.write_text("payoff: [[8, -12, -12], [-12, 0, 0], [-12, 0, 6]]\n")
    out = run_json(capsys, [str(game), "--restarts", "40"])
    assert out["best_value"] == 8.0 and out["horizon"] == 1 and out["certified"]
    assert {vc["value"] for vc in out["value_counts"]} <= {8.0, 6.0, 0.0}


@pytest.mark.parametrize("content, fragment", [
    ("payoff: [[1, 2], [3]]\n", "rows must have equal length"),
    ("payof: [[1]]\n", "unknown field(s) ['payof']"),
    ("payoff: [[1, x]]\n", "row 0 column 1: expected a finite number"),
    ("payoff: [[1, 2]\n", "not valid YAML"),
])
def test_bad_matrix_game(tmp_path, capsys, content, fragment):
    game = tmp_path / "bad.yml"
    game.write_text(content)
    assert main([str(game)]) == 2
    assert fragment in capsys.readouterr().err


def test_errors_are_reported_not_raised(tmp_path, capsys):
    assert main([str(DPOMDP / "dectiger.dpomdp")]) == 2
    assert "--horizon is required" in capsys.readouterr().err
    bad = tmp_path / "bad.dpomdp"
    bad.write_text("agents: 2\ndiscount: x\n")
    assert main([str(bad), "--horizon", "2"]) == 2
    assert "line 2: expected the discount factor" in capsys.readouterr().err
    assert main([str(tmp_path / "missing.dpomdp"), "--horizon", "2"]) == 2
    assert main([str(DPOMDP / "dectiger.dpomdp"), "--horizon", "2", "--discount", "2"]) == 2
    assert "discount must be in [0, 1]" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main([str(DPOMDP / "dectiger.dpomdp"), "--horizon", "0"])


def test_shipped_problem_by_name_from_any_directory(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)  # nothing here: the name must resolve to the package's file
    out = run_json(capsys, ["dectiger", "--horizon", "2", "--restarts", "10"])
    assert out["best_value"] == pytest.approx(-4.0, abs=1e-9) and out["agents"] == 2
    assert main(["no_such_problem", "--horizon", "2"]) == 2
    assert "no_such_problem" in capsys.readouterr().err


def test_shipped_problems_are_the_documented_ones():
    from decadqn_core.tabular import problems

    assert problems.names() == ["broadcastChannel", "dectiger", "example", "recycling"]
    assert (problems.path("dectiger").parent / "NOTICE.md").exists()
