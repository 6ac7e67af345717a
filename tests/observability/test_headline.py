"""The line `decadqn train` ends with says when the learned policy is below the random one."""
from services.observe.run_plot import headline


def test_a_run_below_the_random_policy_says_so_and_one_above_does_not():
    short = {"final_test_return": 0.0, "final_test_win_rate": 0.0, "random_test_return": 2.08,
             "random_test_win_rate": 0.0, "grad_steps": 10}
    text = headline(short, smax=True)
    assert text.startswith("final greedy test win rate 0, return 0 | random policy: win rate 0, return 2.08")
    assert "below the random policy" in text and "10 gradient steps" in text
    learned = dict(short, final_test_return=9.5, final_test_win_rate=0.8)
    assert "below" not in headline(learned, smax=True)
