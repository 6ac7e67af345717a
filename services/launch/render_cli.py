"""`decadqn render RUN_DIR`: greedy episodes of a saved run, as a GIF (SMAX) or a text trace.

The run's config.yaml and newest learner checkpoint (as `decadqn eval` reads them) give the
environment and the agents; one episode at a time is played greedily, one env step per frame,
on the host. SMAX frames draw every unit at its position (allies blue, enemies red, the disc's
area its health, a dead unit a cross) with the step's reward and the outcome; OvercookedV1
and V2 frames are jaxmarl's own visualizers' (the grid, agents, pots and items); the exact
problems and the matrix games (no picture to draw) get a text trace of each step's joint
action and reward.
"""
from __future__ import annotations

import argparse
import io
from pathlib import Path
import sys

DRAWN = ("smax", "overcooked_v2", "overcooked")
TRACED = ("dpomdp", "matrix_game")


def play(run_dir: Path, episodes: int, seed: int):
    """[(per episode: [(env state on the host, actions, reward, won, done), ...])], cfg."""
    import jax
    import numpy as np

    from decadqn_core.acting import select_actions
    from decadqn_core.rollout import init_carry
    from services.launch.eval_cli import load_saved

    cfg, trainer, train, _ = load_saved(run_dir)
    env, agent, params = trainer.env, trainer.agent, train.params["agent"]

    @jax.jit
    def step(carry, key):
        k_act, k_env = jax.random.split(key)
        ts = carry.ts
        h, action = select_actions(agent, params, carry.h, ts.obs, ts.first, ts.avail, 0.0, k_act)
        env_state, nts = jax.vmap(env.step)(jax.random.split(k_env, 1), carry.env_state, action)
        return carry._replace(env_state=env_state, ts=nts, h=h), action, nts

    out = []
    key = jax.random.PRNGKey(seed)
    for _ in range(episodes):
        key, k0 = jax.random.split(key)
        carry = init_carry(env, agent, k0, 1)
        frames = [(jax.device_get(carry.env_state), None, 0.0, False, False)]
        for _t in range(trainer.spec.max_steps):
            key, k = jax.random.split(key)
            before = carry
            carry, action, nts = step(carry, k)
            done = bool(np.asarray(nts.terminated | nts.truncated)[0])
            # The state the step produced; at the end that is the next episode's reset, so the
            # last frame shows the state before the final step with the outcome written on it.
            shown = before.env_state if done else carry.env_state
            frames.append((jax.device_get(shown), np.asarray(action)[0], float(np.asarray(nts.reward)[0]),
                           bool(np.asarray(nts.won)[0]), done))
            if done:
                break
        out.append(frames)
    return out, cfg


def _save_gif(images, path: Path, fps: int) -> int:
    images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
    return len(images)


def smax_gif(episodes, cfg, path: Path, fps: int = 6) -> int:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from PIL import Image

    images = []
    for e, frames in enumerate(episodes):
        total = 0.0
        for t, (st, _action, reward, won, done) in enumerate(frames):
            total += reward
            s = st.state
            pos = np.asarray(s.unit_positions)[0]
            alive = np.asarray(s.unit_alive)[0].astype(bool)
            health = np.asarray(s.unit_health)[0]
            teams = np.asarray(s.unit_teams)[0]
            fig, ax = plt.subplots(figsize=(4, 4), dpi=70)
            top = max(32.0, float(pos.max()) + 2)
            ax.set_xlim(0, top)
            ax.set_ylim(0, top)
            ax.set_aspect("equal")
            ax.set_xticks([])
            ax.set_yticks([])
            for i in range(len(pos)):
                color = "tab:blue" if teams[i] == 0 else "tab:red"
                if alive[i]:
                    ax.scatter(*pos[i], s=20 + 3 * max(float(health[i]), 0.0), c=color, alpha=0.8)
                else:
                    ax.scatter(*pos[i], s=40, c=color, marker="x")
            outcome = (" won" if won else " lost or drawn") if done else ""
            ax.set_title(f"SMAX {cfg.env.map} ep {e} step {t}: return {total / cfg.env.reward_scale:.2f}{outcome}",
                         fontsize=8)
            buf = io.BytesIO()
            fig.savefig(buf, format="png")
            plt.close(fig)
            buf.seek(0)
            images.append(Image.open(buf).convert("P", palette=Image.ADAPTIVE))
    return _save_gif(images, path, fps)


def overcooked_gif(episodes, cfg, path: Path, fps: int = 6) -> int:
    """jaxmarl's visualizers draw each frame: OvercookedV2Visualizer's state renderer, or v1's
    grid renderer on the maze map without the fixed padding of its agent_view_size 5."""
    import jax
    import numpy as np
    from PIL import Image

    from decadqn_core.envs._jaxmarl_common import import_jaxmarl

    import_jaxmarl()
    if cfg.env.name == "overcooked_v2":
        from jaxmarl.viz.overcooked_v2_visualizer import OvercookedV2Visualizer

        viz = OvercookedV2Visualizer()
        draw = lambda st: np.asarray(viz._render_state(st))  # noqa: E731
    else:
        from jaxmarl.viz.overcooked_visualizer import TILE_PIXELS, OvercookedVisualizer

        pad = 5 - 2  # jaxmarl v1 pads the maze by its hard-coded agent_view_size 5

        def draw(st):
            grid = np.asarray(st.maze_map[pad:-pad, pad:-pad, :])
            return OvercookedVisualizer._render_grid(grid, tile_size=TILE_PIXELS, highlight_mask=None,
                                                     agent_dir_idx=st.agent_dir_idx, agent_inv=st.agent_inv)

    from PIL import ImageDraw

    images = []
    for e, frames in enumerate(episodes):
        total = 0.0
        for t, (st, _action, reward, _won, done) in enumerate(frames):
            total += reward
            one = jax.tree_util.tree_map(lambda x: x[0], st)
            grid = Image.fromarray(np.asarray(draw(one), dtype=np.uint8))
            # A caption band: which step of which episode, and the return so far (it also keeps
            # frames of a standing-still policy apart, which a GIF writer would merge).
            frame = Image.new("RGB", (max(grid.width, 160), grid.height + 14), "white")
            frame.paste(grid, (0, 14))
            ImageDraw.Draw(frame).text((2, 1), f"ep {e} step {t} return {total:g}{' (end)' if done else ''}",
                                       fill="black")
            images.append(frame.convert("P", palette=Image.ADAPTIVE))
    return _save_gif(images, path, fps)


def trace(episodes, cfg) -> str:
    lines = []
    for e, frames in enumerate(episodes):
        total = 0.0
        for t, (_, action, reward, _, done) in enumerate(frames[1:], start=1):
            total += reward
            lines.append(f"episode {e} step {t}: joint action {list(map(int, action))} reward {reward:g}"
                         f"{' (end)' if done else ''}")
        lines.append(f"episode {e}: return {total:g}")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="decadqn render", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--episodes", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=None, help="default: RUN_DIR/render/episodes.gif (or .txt)")
    args = ap.parse_args(argv)
    if args.episodes < 1:
        print("decadqn render: --episodes must be >= 1", file=sys.stderr)
        return 2
    try:
        episodes, cfg = play(args.run_dir, args.episodes, args.seed)
    except (FileNotFoundError, ValueError) as exc:
        print(f"decadqn render: {exc}", file=sys.stderr)
        return 2
    name = cfg.env.name
    if name not in DRAWN + TRACED:
        print(f"decadqn render: env.name {name!r} is not drawn yet (SMAX and Overcooked are; dpomdp and matrix "
              "games get a text trace)", file=sys.stderr)
        return 2
    out = args.out or args.run_dir / "render" / ("episodes.gif" if name in DRAWN else "episodes.txt")
    out.parent.mkdir(parents=True, exist_ok=True)
    if name in DRAWN:
        n = (smax_gif if name == "smax" else overcooked_gif)(episodes, cfg, out)
        print(f"gif: {out} ({n} frames, {out.stat().st_size} bytes, {args.episodes} episode(s))")
    else:
        out.write_text(trace(episodes, cfg))
        print(out.read_text(), end="")
        print(f"trace: {out}")
    return 0
