"""`decadqn render RUN_DIR`: a saved run's greedy episodes as a GIF (SMAX) or a text trace (the
exact and matrix games), read through the same loader as `decadqn eval`."""
import jax
import numpy as np
from PIL import Image
import pytest

from decadqn_core import config as C
from decadqn_core.curves import RunDir
from decadqn_core.fused import FusedTrainer
from decadqn_core.presets import CONFIG_DIR
from services.launch import render_cli
from services.roles import checkpoint as ckpt


def saved(tmp_path, preset, *overrides):
    """A run directory holding a config and an (untrained) learner checkpoint: what render
    reads, without a training program."""
    cfg = C.load(CONFIG_DIR / "smoke" / preset, ["run.progress_bar=false", *overrides])
    run = RunDir(tmp_path / "run")
    run.write_config(cfg)
    state = FusedTrainer(cfg).learner.init(jax.random.PRNGKey(4))
    ckpt.save(run.path / "checkpoints" / "learner", state, jax.random.PRNGKey(0),
              {"grad_steps": 0, "env_steps": 0}, (run.path / "config.yaml").read_text())
    return run.path


@pytest.mark.slow  # compiles a SMAX step and draws frames
def test_a_smax_run_renders_as_a_gif_of_its_episodes(tmp_path, capsys):
    path = saved(tmp_path, "smax_3m.yaml", "network.hidden=8", "env.max_steps=12")
    assert render_cli.main([str(path), "--episodes", "2", "--seed", "1"]) == 0
    out = capsys.readouterr().out
    gif = path / "render" / "episodes.gif"
    with Image.open(gif) as im:
        frames = im.n_frames
        assert im.size[0] > 100 and im.size[1] > 100
        im.seek(frames // 2)
        assert len({tuple(p) for p in np.asarray(im.convert("RGB")).reshape(-1, 3)[::97]}) > 3  # not blank
    assert frames > 2 and f"({frames} frames" in out
    episodes, _ = render_cli.play(path, 2, 1)
    assert frames == sum(len(e) for e in episodes) and all(2 <= len(e) <= 13 for e in episodes)


@pytest.mark.slow  # compiles an OvercookedV2 step and jaxmarl's renderer
def test_an_overcooked_v2_run_renders_with_jaxmarls_visualizer(tmp_path, capsys):
    path = saved(tmp_path, "overcooked_v2_cramped_room.yaml", "network.hidden=8", "env.max_steps=6")
    assert render_cli.main([str(path)]) == 0
    with Image.open(path / "render" / "episodes.gif") as im:
        assert im.n_frames == 7  # the reset and six steps
        assert len({tuple(p) for p in np.asarray(im.convert("RGB")).reshape(-1, 3)[::31]}) > 3
    assert "(7 frames" in capsys.readouterr().out


@pytest.mark.slow  # compiles the climbing game's step
def test_a_matrix_game_run_renders_as_a_text_trace_with_its_payoff(tmp_path, capsys):
    path = saved(tmp_path, "matrix_climb.yaml")
    assert render_cli.main([str(path), "--episodes", "3"]) == 0
    text = (path / "render" / "episodes.txt").read_text()
    payoff = np.array([[11, -30, 0], [-30, 7, 6], [0, 0, 5]], float)
    lines = [line for line in text.splitlines() if "joint action" in line]
    assert len(lines) == 3  # one step an episode
    for line in lines:
        a0, a1 = (int(x) for x in line.split("[")[1].split("]")[0].split(","))
        assert float(line.split("reward ")[1].split()[0]) == payoff[a0, a1]
    assert "trace:" in capsys.readouterr().out


def test_render_of_a_directory_without_a_run_says_so(tmp_path, capsys):
    assert render_cli.main([str(tmp_path)]) == 2
    assert "no config.yaml" in capsys.readouterr().err
