"""Our fused trainer against JaxMARL's QLearning script in one process, calls interleaved.

    .venv/bin/python benchmarks/vs_jaxmarl_inproc.py --jaxmarl /path/to/JaxMARL --algo vdn \
        [--updates 40 60] [--epochs 8 1] [--reps 5]

`benchmarks/vs_jaxmarl.py` times whole processes one after the other; on a VM whose speed
drifts by 30% within an hour, a gap of 8% between two such runs is hard to place. Here both
programs run in one process and share its XLA client, and their calls alternate, so drift
slows both alike. JaxMARL's `baselines/QLearning/<algo>_rnn.py` is imported from the checkout
as it is (nothing of it is copied); its own `env_from_config` and `make_train` build its
training program from its own YAML files (`config.yaml` with `alg/ql_rnn_smax.yaml`, as
`+alg=ql_rnn_smax` composes them; the map, the hidden size, no test during training, one
seed), jitted as its `single_run` does (`jax.jit(jax.vmap(train))`). It needs `make bench-deps`.

Theirs is one program for a whole run of U updates, so it is timed at two values of U and
the marginal cost of an iteration (a rollout of 16 x 128 env steps and its epochs of
gradient steps) is the difference over the extra updates. Both U must be past their first
learning update, so that every marginal iteration learns: their flashbax buffer can be sampled
once it holds BUFFER_BATCH_SIZE = 32 rollouts (its time axis is rollouts), so the first update
is the 32nd, whatever LEARNING_STARTS (10,000 env steps, 5 rollouts) says. Ours is the run's own
chunk program (`FusedTrainer.make_chunk` of `log_interval`'s 10 iterations) called as a run
calls it, its metrics fetched after each call, from a state that learns in every iteration,
for the same two lengths. `--epochs 8 1` times both at 8 and at 1 gradient step an
iteration, which splits an iteration into its rollout R and its gradient step G on each side.
"""
from __future__ import annotations

import argparse
import copy
import importlib.util
import os
from pathlib import Path
import statistics
import sys
import time

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def load_jaxmarl_script(root: Path, algo: str):
    qdir = root / "baselines" / "QLearning"
    script = qdir / f"{algo}_rnn.py"
    if not script.exists():
        raise SystemExit(f"--jaxmarl: {script} not found (give the root of a FLAIROx/JaxMARL checkout)")
    sys.path.insert(0, str(qdir))
    spec = importlib.util.spec_from_file_location(f"jaxmarl_{algo}_rnn", script)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module, qdir


def their_config(qdir: Path, smax_map: str, hidden: int, updates: int, epochs: int) -> dict:
    from omegaconf import OmegaConf

    base = OmegaConf.to_container(OmegaConf.load(qdir / "config" / "config.yaml"))
    alg = OmegaConf.to_container(OmegaConf.load(qdir / "config" / "alg" / "ql_rnn_smax.yaml"))
    alg.update(MAP_NAME=smax_map, HIDDEN_SIZE=hidden, TEST_DURING_TRAINING=False, NUM_EPOCHS=epochs)
    alg["TOTAL_TIMESTEPS"] = updates * alg["NUM_STEPS"] * alg["NUM_ENVS"]
    base.update(alg=alg, NUM_SEEDS=1, SAVE_PATH=None, WANDB_MODE="disabled")
    return {**base, **base["alg"]}  # as their single_run merges them


def theirs(module, qdir: Path, smax_map: str, hidden: int, updates: int, epochs: int):
    import jax

    config = their_config(qdir, smax_map, hidden, updates, epochs)
    env, _ = module.env_from_config(copy.deepcopy(config))
    program = jax.jit(jax.vmap(module.make_train(config, env)))
    rngs = jax.random.split(jax.random.PRNGKey(0), 1)

    def call():
        jax.block_until_ready(program(rngs))

    return call, config["NUM_STEPS"] * config["NUM_ENVS"]


def ours(algo: str, smax_map: str, hidden: int, epochs: int, lengths: list[int]):
    import jax

    from decadqn_core import config as C
    from decadqn_core import presets
    from decadqn_core.fused import FusedTrainer

    cfg = C.load(presets.resolve(f"smax/{smax_map}"),
                 [f"algo.name={algo}", f"network.hidden={hidden}", "train.test_interval=0",
                  "train.total_timesteps=100000000", f"train.num_epochs={epochs}", "run.progress_bar=false"])
    trainer = FusedTrainer(cfg)
    holder = {"state": trainer.init()}
    warm = trainer.make_chunk(1)
    while not trainer.learns_after(int(holder["state"].iteration)):
        holder["state"], _ = warm(holder["state"])
    chunk, per_call = trainer.make_chunk(trainer.chunk_iters), trainer.chunk_iters
    calls = {}
    for n in lengths:
        if n % per_call:
            raise SystemExit(f"--updates: {n} is not a multiple of our run's chunk of {per_call} iterations")

        def call(n=n):
            for _ in range(n // per_call):  # as a run calls them, its rows fetched after each
                holder["state"], metrics = chunk(holder["state"])
                assert float(jax.device_get(metrics["learned"]).min()) == 1.0

        calls[n] = call
    return calls, trainer.steps_per_iteration


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--jaxmarl", type=Path, required=True, help="root of a FLAIROx/JaxMARL checkout")
    ap.add_argument("--algo", default="vdn", choices=["vdn", "qmix"])
    ap.add_argument("--map", default="3m")
    ap.add_argument("--hidden", type=int, default=64)
    ap.add_argument("--updates", nargs=2, type=int, default=[40, 60], metavar=("SHORT", "LONG"),
                    help="iterations of each timed call (theirs: whole runs of that many updates)")
    ap.add_argument("--epochs", nargs="+", type=int, default=[8], help="gradient steps an iteration")
    ap.add_argument("--reps", type=int, default=5)
    args = ap.parse_args(argv)
    os.environ.setdefault("WANDB_MODE", "disabled")
    module, qdir = load_jaxmarl_script(args.jaxmarl, args.algo)
    short, long_ = args.updates
    config = their_config(qdir, args.map, args.hidden, short, args.epochs[0])
    first = max(int(config["LEARNING_STARTS"]) // (config["NUM_STEPS"] * config["NUM_ENVS"]) + 1,
                config["BUFFER_BATCH_SIZE"])
    if not first < short < long_:
        raise SystemExit(f"--updates: need {first} < SHORT < LONG (their first update is iteration {first})")

    calls, steps = {}, {}
    for e in args.epochs:
        t0 = time.perf_counter()
        for u in (short, long_):
            calls[("jaxmarl", e, u)], steps["jaxmarl"] = theirs(module, qdir, args.map, args.hidden, u, e)
        ours_calls, steps["ours"] = ours(args.algo, args.map, args.hidden, e, [short, long_])
        for u in (short, long_):
            calls[("ours", e, u)] = ours_calls[u]
        for key, call in calls.items():
            if key[1] == e:
                call()  # compiles, and a first run
        print(f"epochs {e}: built and compiled in {time.perf_counter() - t0:.0f} s", flush=True)
    assert steps["jaxmarl"] == steps["ours"], steps

    wall: dict = {k: [] for k in calls}
    cpu: dict = {k: [] for k in calls}  # the process's CPU seconds: what a slower VM does not inflate
    order = list(calls)
    for rep in range(args.reps):
        for key in (order if rep % 2 == 0 else order[::-1]):
            t0, c0 = time.perf_counter(), time.process_time()
            calls[key]()
            wall[key].append(time.perf_counter() - t0)
            cpu[key].append(time.process_time() - c0)
        line = ", ".join(f"{k[0]} e{k[1]} u{k[2]} {wall[k][-1]:.2f}s" for k in order)
        print(f"round {rep + 1}: {line}", flush=True)

    def marginal(times, who, e):  # per round: the long call less the short one, a round's drift shared
        return [(b - a) / (long_ - short) for a, b in zip(times[(who, e, short)], times[(who, e, long_)])]

    print(f"\nSMAX {args.map} {args.algo}, hidden {args.hidden}, {steps['ours']} env steps an iteration; "
          f"{args.reps} interleaved rounds, medians; {os.cpu_count()} CPUs")
    print(f"| epochs | side | {short} iterations (s) | {long_} iterations (s) | marginal ms an iteration "
          "| marginal env steps/s | ours / JaxMARL, per round: median [min, max] | the same in CPU seconds |")
    print("|---|---|---|---|---|---|---|---|")
    per_iter = {}
    for e in args.epochs:
        for who in ("jaxmarl", "ours"):
            a, b = (statistics.median(wall[(who, e, u)]) for u in (short, long_))
            per_iter[(who, e)] = statistics.median(marginal(wall, who, e))
            cells = ["", ""]
            if who == "ours":
                for j, times in enumerate((wall, cpu)):
                    r = [t / o for t, o in zip(marginal(times, "jaxmarl", e), marginal(times, "ours", e))]
                    cells[j] = f"**{statistics.median(r):.2f}x** [{min(r):.2f}, {max(r):.2f}]"
            print(f"| {e} | {who} | {a:.2f} | {b:.2f} | {1e3 * per_iter[(who, e)]:.1f} "
                  f"| {steps[who] / per_iter[(who, e)]:,.0f} | {cells[0]} | {cells[1]} |")
    if len(args.epochs) >= 2:
        hi, lo = max(args.epochs), min(args.epochs)
        print(f"\nsplit from {hi} and {lo} epochs: R = rollout and the rest of an iteration, G = one gradient step")
        for who in ("jaxmarl", "ours"):
            g = (per_iter[(who, hi)] - per_iter[(who, lo)]) / (hi - lo)
            r = per_iter[(who, lo)] - lo * g
            print(f"{who:8s} R {1e3 * r:6.1f} ms, G {1e3 * g:6.1f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
