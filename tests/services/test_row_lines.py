"""What a distributed run's job log shows without a terminal: one line per curve row."""
from services.launch.driver import row_line


def test_train_and_test_rows_become_one_line_each():
    train = {"kind": "train", "env_steps": 4096, "grad_steps": 12, "train_return": 1.25, "train_win_rate": 0.5,
             "loss": 0.031, "eps": 0.2, "env_steps_per_s": 812.4}
    assert row_line(train) == ("train at 4096 env steps, 12 updates: return 1.25 win rate 0.5 loss 0.031 eps 0.2 "
                               "env steps/s 812")
    test = {"kind": "test", "env_steps": 8192, "test_return": 2.0, "test_win_rate": 0.75}
    assert row_line(test) == "test at 8192 env steps: return 2 win rate 0.75"
    assert row_line({"kind": "train", "env_steps": 0, "grad_steps": 0}) == "train at 0 env steps, 0 updates:"
