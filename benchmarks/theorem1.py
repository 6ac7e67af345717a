"""Theorem 1 as an experiment: train the tabular, sample-based Dec-ADQN until it has converged
(an exact fixed-point residual under a stated tolerance, one greedy policy over the last
snapshots) or reaches its cap, then ask of every converged seed whether its policy is
person-by-person optimal (exact best responses). IQL, whose fixed points carry no such
guarantee, beside it.

    .venv/bin/python benchmarks/theorem1.py [--seeds 5] [--problems dectiger:3 ...] \
        [--out docs/results/theorem1]

Claim: every converged Dec-ADQN seed is PBP. Refuted by one converged, non-PBP seed (its
certificate, which agent gains and by how much, is printed). Seeds that reach the cap are
reported as not converged, never as results about PBP. The residual is measured under the
epsilon-greedy behaviour the updates sample (decadqn_core/tabular/fixed_point.py), and the
gap between that projection and the theorem's (under pi itself) is reported per problem.
Resumable: each finished (problem, algorithm) is kept in OUT/results.json.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path
import sys
import time

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

# (The shipped example.dpomdp fails the strict reader: an action index out of range at line 199.)
# What docs/results/theorem1 holds (--all): the tabular rows where the exact residual per
# snapshot is affordable, the neural rows up to horizon 4.
TABULAR_ALL = ["climb:1", "penalty:1", "dectiger:2", "dectiger:3", "broadcastChannel:3", "recycling:3"]
NEURAL_ALL = ["dectiger:2", "dectiger:3", "dectiger:4", "recycling:3", "recycling:4", "broadcastChannel:3",
              "broadcastChannel:4"]
DEFAULT_PROBLEMS = ["climb:1", "penalty:1", "dectiger:2", "dectiger:3", "dectiger:4", "broadcastChannel:3",
                    "recycling:3"]
KEEP = "## What it says about Theorem 1"
DEFAULT_OUT = REPO / "docs" / "results" / "theorem1"
GAMES = {"climb": [[11, -30, 0], [-30, 7, 6], [0, 0, 5]],
         "penalty": [[10, 0, -10], [0, 2, 0], [-10, 0, 10]]}


def load(name: str):
    from decadqn_core.tabular import problems
    from decadqn_core.tabular.dpomdp_parser import read_dpomdp
    from decadqn_core.tabular.matrix_game import matrix_game

    if name in GAMES:
        return matrix_game(GAMES[name])
    return read_dpomdp(problems.path(name))


def optimum(model, horizon: int, restarts: int = 50) -> float:
    """The best PBP value DAPI finds from random starts (the published optimum where known)."""
    from decadqn_core.tabular.dapi import run_restarts

    return max(run_restarts(model, horizon, restarts, seed=0).values)


def one(problem: str, algo: str, seeds: int, args) -> dict:
    from decadqn_core.tabular.dapi import value_scale
    from decadqn_core.tabular.evaluation import resolve_discount
    from decadqn_core.tabular.fixed_point import greedy_gaps, projection_gap
    from decadqn_core.tabular.sample_learner import TabularLearner, TabularSettings

    name, horizon = problem.split(":")
    horizon = int(horizon)
    model = load(name)
    best = optimum(model, horizon)
    rows = []
    gap = None
    for seed in range(seeds):
        s = TabularSettings(algo=algo, eps_floor=args.eps_floor, max_episodes=args.max_episodes, seed=seed,
                            tol=args.tol)
        t0 = time.perf_counter()
        run = TabularLearner(model, horizon, s).run()
        if algo == "dec_adqn" and gap is None:
            gap = projection_gap(model, run.policy, s.eps_floor)
        fp_gaps = greedy_gaps(model, run.policy, s.eps_floor) if algo == "dec_adqn" else None
        scale = value_scale(model, horizon, resolve_discount(model, None))
        # Tables within δ of the exact ones pick actions within 2δ of the best: a smaller gap
        # is below what the stated tolerance resolves.
        rows.append({"seed": seed, "converged": run.converged, "pbp": run.pbp, "value": run.value,
                     "eps_greedy": None if fp_gaps is None else max(fp_gaps) <= 2 * args.tol * scale + 1e-9,
                     "eps_greedy_gaps": fp_gaps,
                     "optimal": abs(run.value - best) <= 1e-3 * max(1.0, abs(best)), "gains": list(run.gains),
                     "episodes": run.episodes, "env_steps": run.env_steps, "updates": run.updates,
                     "residual": run.snapshots[-1].residual if run.snapshots else None,
                     "curve": [[x.env_steps, x.residual, x.value] for x in run.snapshots],
                     "wall_s": round(time.perf_counter() - t0, 1)})
        print(f"  {problem} {algo} seed {seed}: {'converged' if run.converged else 'cap'} at {run.env_steps} env "
              f"steps, value {run.value:.3f}, {'PBP' if run.pbp else 'not PBP: gains ' + str(run.gains)}", flush=True)
    return {"problem": problem, "algo": algo, "optimum": best,
            "value_scale": value_scale(model, horizon, resolve_discount(model, None)),
            "projection_gap_at_floor": gap, "seeds": rows}


# The neural rows: the fused trainer on the `dpomdp` env from the smoke preset, every seed of a
# (problem, algorithm) vmapped in one program, read after every log chunk (rollouts of two
# episodes in each of NEURAL_ENVS envs).
NEURAL = ("dec_adqn", "iql", "vdn", "qmix", "qplex")
NEURAL_ENVS = 16
NEURAL_CHUNK_ROLLOUTS = 24


def neural_config(problem: str, horizon: int, algo: str, seeds: int, args, discount: float, reward_scale: float):
    from decadqn_core import config as C
    from decadqn_core.presets import CONFIG_DIR

    chunk = NEURAL_CHUNK_ROLLOUTS * NEURAL_ENVS * 2 * horizon
    return C.load(CONFIG_DIR / "smoke" / "dpomdp_dectiger.yaml", [
        f"env.problem={problem}", f"env.horizon={horizon}", f"train.num_steps={2 * horizon}", f"algo.name={algo}",
        "run.progress_bar=false", f"train.num_envs={NEURAL_ENVS}", f"train.log_interval={chunk}",
        f"train.total_timesteps={args.neural_cap_chunks * chunk}", "train.test_interval=0",
        f"train.eps_finish={args.eps_floor}", f"train.eps_decay={args.neural_eps_chunks / args.neural_cap_chunks}",
        "train.lr_linear_decay=true", f"train.gamma={discount}", f"train.num_seeds={seeds}",
        # Rewards in units of the problem's largest: unscaled (Dec-Tiger's +-100), the agents'
        # GRUs saturated and their Q stopped depending on the observations at all.
        f"env.reward_scale={1.0 / reward_scale}"])


def neural_one(problem: str, algo: str, seeds: int, args) -> dict:
    """Every seed vmapped; after each chunk each seed's Q_i are read over every observation
    history and its greedy policy evaluated exactly. Converged, first time it holds: ε at its
    floor, one greedy policy over the last `stable` snapshots, and (Dec-ADQN) the exact
    residual of the Q_i against the projection of U^π onto observation histories under the
    ε-greedy behaviour (fixed_point.observation_residual) at most tol x the value scale on the
    common cells; for the others, which have no such fixed point, the Q_i's largest change
    between snapshots on those cells under the same tolerance. The run stops once every seed
    has converged, or at the cap; a seed is judged at its convergence snapshot."""
    import jax
    import numpy as np

    from decadqn_core.envs.dpomdp_eval import GreedyTables
    from decadqn_core.fused import FusedTrainer
    from decadqn_core.tabular.dapi import certify, value_scale
    from decadqn_core.tabular.evaluation import joint_value, resolve_discount
    from decadqn_core.tabular.fixed_point import (
        exact_u,
        observation_greedy_gaps,
        observation_projection,
        observation_residual,
    )
    from decadqn_core.tabular.policy import JointPolicy

    name, horizon = problem.split(":")
    horizon = int(horizon)
    model = load(name)
    best = optimum(model, horizon)
    discount = resolve_discount(model, None)
    scale = value_scale(model, horizon, discount)
    cfg = neural_config(name, horizon, algo, seeds, args, discount, model.reward_scale)
    trainer = FusedTrainer(cfg)
    tables = GreedyTables(trainer.agent, model, horizon)
    floor_at = args.neural_eps_chunks * cfg.train.log_interval
    tol = args.neural_tol * scale
    track = [{"policies": [], "q": None, "curve": [], "done": None} for _ in range(seeds)]
    t0 = time.perf_counter()

    def judge(env_step, grad_steps, policy, value, res) -> dict:
        """A seed's record at one snapshot: its PBP certificate and its greedy gaps at the floor."""
        cert = certify(model, policy, discount)
        return {"env_steps": env_step, "updates": grad_steps, "value": value, "pbp": cert.certified,
                "gains": [float(g) for g in cert.gaps], "residual": res.q_common, "residual_mean": res.q_mean,
                "eps_greedy_gaps": list(observation_greedy_gaps(model, policy, args.eps_floor, discount)),
                "policy": [[np.asarray(x).tolist() for x in per] for per in policy.observation_tables()]}

    def on_chunk(state):
        env_step, grad_steps = (int(np.asarray(x).reshape(-1)[0]) for x in
                                jax.device_get((state.env_step, state.train.grad_steps)))
        params = state.train.params["agent"]
        for i, tr in enumerate(track):
            greedy, q = tables.with_q(jax.tree_util.tree_map(lambda x, i=i: x[i], params) if seeds > 1 else params)
            q = [[x * model.reward_scale for x in per] for per in q]  # back in the problem's units
            policy = JointPolicy.from_observation_tables(model, greedy)
            u_pi = exact_u(model, policy, discount)
            projections = [observation_projection(model, policy, j, args.eps_floor, u_pi, discount)
                           for j in range(model.n_agents)]
            res = observation_residual(model, policy, q, args.eps_floor, discount, projections=projections)
            change = None
            if tr["q"] is not None:
                change = max(float(np.abs(a - b)[w >= 1e-3].max(initial=0.0))
                             for qa, qb, (_, ws) in zip(q, tr["q"], projections) for a, b, w in zip(qa, qb, ws))
            tr["q"] = q
            tr["policies"].append(greedy)
            value = joint_value(model, policy, discount)
            measure = res.q_common if algo == "dec_adqn" else change
            tr["curve"].append([env_step, measure, value])
            stable = len(tr["policies"]) >= args.stable and all(
                all(np.array_equal(a, b) for pa, pb in zip(p, greedy) for a, b in zip(pa, pb))
                for p in tr["policies"][-args.stable:])
            if tr["done"] is None and env_step >= floor_at and stable and measure is not None and measure <= tol:
                tr["done"] = judge(env_step, grad_steps, policy, value, res)
            tr["last"] = (env_step, grad_steps, policy, value, res)
        if all(tr["done"] is not None for tr in track):
            trainer.request_stop()

    trainer.train(run=[None] * seeds, progress=False, on_row=[None] * seeds, on_chunk=on_chunk)
    wall = time.perf_counter() - t0
    rows = []
    for seed, tr in enumerate(track):
        d = tr["done"]
        if d is None:  # the cap: reported as such, judged at its last snapshot for the record only
            d = judge(*tr["last"])
        rows.append({"seed": seed, "converged": tr["done"] is not None, "pbp": d["pbp"], "value": d["value"],
                     "eps_greedy": max(d["eps_greedy_gaps"]) <= 2 * tol + 1e-9, "tol": tol,
                     "eps_greedy_gaps": d["eps_greedy_gaps"],
                     "optimal": abs(d["value"] - best) <= 1e-3 * max(1.0, abs(best)), "gains": d["gains"],
                     "episodes": d["env_steps"] // horizon, "env_steps": d["env_steps"], "updates": d["updates"],
                     "residual": d["residual"], "curve": tr["curve"], "wall_s": round(wall / seeds, 1),
                     "policy": d["policy"]})
        print(f"  {problem} neural {algo} seed {seed}: {'converged' if tr['done'] else 'cap'} at {d['env_steps']} "
              f"env steps, value {d['value']:.3f}, {'PBP' if d['pbp'] else 'not PBP: gains ' + str(d['gains'])}",
              flush=True)
    return {"problem": problem, "algo": f"neural_{algo}", "optimum": best, "value_scale": scale, "tol": args.neural_tol,
            "projection_gap_at_floor": None, "seeds": rows, "wall_s": round(wall, 1),
            "settings": {"cap_env_steps": cfg.train.total_timesteps, "eps_floor_at": floor_at, "lr": cfg.train.lr,
                         "hidden": cfg.network.hidden, "seeds_vmapped": seeds}}


def _greedy_cell(algo: str, conv: list) -> str:
    if algo == "iql":
        return "-"
    return f"{sum(bool(x['eps_greedy']) for x in conv)}/{len(conv)}"


def _neural_paragraph(results: dict, args) -> list[str]:
    neural = [r for r in results.values() if r["algo"].startswith("neural_")]
    if not neural:
        return []
    st = neural[0]["settings"]
    return [" ".join([
        "Neural rows (`neural_*`): the fused trainer on the `dpomdp` env from `configs/smoke/dpomdp_dectiger.yaml`",
        f"(hidden {st['hidden']}, {NEURAL_ENVS} envs, rollouts of two episodes, Adam at lr {st['lr']} decaying",
        "linearly to 0 at the cap, gamma the problem file's, rewards divided by the problem's largest |R(s, a)|",
        f"and the Q_i read back in its units), {st['seeds_vmapped']} seeds vmapped in one program;",
        f"epsilon from 1 to {args.eps_floor} over the first {args.neural_eps_chunks} log chunks",
        f"({NEURAL_CHUNK_ROLLOUTS} rollouts each: {st['eps_floor_at']} env steps at {neural[0]['problem']}),",
        "then stays; after every log chunk each seed's Q_i are read over every observation history.",
        "Converged, the first time it holds: epsilon at its floor, one greedy policy over the last",
        f"{args.stable} snapshots, and for Dec-ADQN the exact residual of its Q_i against the projection of",
        "U^pi onto observation histories under that behaviour (fixed_point.observation_residual; the agents see",
        f"observations, not their own actions) at most {args.neural_tol} x the value scale on every cell reached",
        "with probability >= 1e-3; for IQL, VDN, QMIX and QPLEX, which have no such fixed point, the Q_i's largest",
        "change between snapshots on those cells under the same tolerance. The run stops when every seed has",
        f"converged; a seed is judged at the snapshot where it converged. Cap: {args.neural_cap_chunks} chunks",
        f"({st['cap_env_steps']} env steps at {neural[0]['problem']}; the cap's seeds are judged at their last",
        "snapshot, marked ~, never counted as results)."]), ""]


def total_wall_s(results: dict) -> float:
    """What the rows cost: a neural row's seeds share one program (its wall), a tabular row's
    run one after another (their walls summed)."""
    return sum(r["wall_s"] if r["algo"].startswith("neural_") else sum(s["wall_s"] for s in r["seeds"])
               for r in results.values())


def markdown(results: dict, args, command: str) -> str:
    lines = ["# Theorem 1 as a test: converged Dec-ADQN seeds and PBP", "",
             "One command makes the whole table: `python benchmarks/theorem1.py --all` (resumable: the rows "
             f"already in results.json are kept and skipped; the {len(results)} rows here took "
             f"{total_wall_s(results) / 60:.0f} min in all on the 2-core CPU machine, some beside other work). "
             f"This one was made by `{command}` "
             "(benchmarks/theorem1.py: the claim and what refutes it are in its docstring).", "",
             f"Tabular, sample-based learners (decadqn_core/tabular/sample_learner.py): epsilon decays from 1 to "
             f"{args.eps_floor} over 20k episodes, then stays; converged = the exact fixed-point residual (under "
             f"that behaviour) at most {args.tol} x the problem's value scale on every cell reached with "
             "probability >= 1e-3, and one greedy policy over the last 5 snapshots (Dec-ADQN); for IQL, "
             "which has no exact fixed point to compare with, the tables' largest change between snapshots "
             f"under the same tolerance. Cap: {args.max_episodes} episodes.", "",
             "Columns: *PBP among converged*, what Theorem 1 predicts; *greedy at the floor*, whether the "
             "converged policy is greedy in the exact projection under the epsilon-greedy behaviour, to within "
             "twice the tolerance (tables within delta of exact pick actions within 2 delta of the best: the "
             "fixed-point condition the sampled updates meet, fixed_point.greedy_gaps); *gap*, the "
             "largest difference between that projection and the theorem's (under pi) for the first seed's "
             "policy. A converged seed that is greedy at the floor but not PBP is the floor's doing, not a "
             "counterexample to Theorem 1, whose projection is under pi itself.", "",
             *_neural_paragraph(results, args),
             "| problem | algorithm | seeds | converged | PBP among converged | greedy at the floor | optimal | "
             "env steps to converge (median) | values | gap |", "|---|---|---|---|---|---|---|---|---|---|"]
    counter = []
    for key in sorted(results):
        r = results[key]
        seeds = r["seeds"]
        conv = [x for x in seeds if x["converged"]]
        steps = sorted(x["env_steps"] for x in conv)
        med = steps[len(steps) // 2] if steps else "-"
        vals = ", ".join(f"{x['value']:.2f}{'ᴾ' if x['pbp'] else ''}{'' if x['converged'] else '~'}" for x in seeds)
        gap = r["projection_gap_at_floor"]
        lines.append(f"| {r['problem']} | {r['algo']} | {len(seeds)} | {len(conv)} | "
                     f"{sum(x['pbp'] for x in conv)}/{len(conv)} | "
                     f"{_greedy_cell(r['algo'], conv)} | {sum(x['optimal'] for x in seeds)} | {med} | "
                     f"{vals} | {'-' if gap is None else f'{gap:.3g}'} |")
        for x in conv:
            if not x["pbp"]:
                why = ("" if r["algo"] not in ("dec_adqn", "neural_dec_adqn") else
                       f"; greedy in the floor's projection to within {max(x['eps_greedy_gaps']):.3g} (<= twice the "
                       f"tolerance, {2 * r.get('tol', 0.01) * r['value_scale']:.3g}: the floor's and the tolerance's "
                       "doing)" if x["eps_greedy"] else
                       "; NOT greedy in the floor's projection beyond twice the tolerance: a counterexample")
                counter.append(f"* {r['problem']} {r['algo']} seed {x['seed']}: value {x['value']:.3f}, "
                               f"best-response gains {[round(g, 3) for g in x['gains']]}{why}")
    lines += ["", "Values: ᴾ PBP, ~ not converged (cap reached).", ""]
    lines += ["## Converged and not PBP", ""] + (counter or ["None."]) + [""]
    return "\n".join(lines)


def plot(results: dict, out: Path) -> Path | None:
    """The residual (common cells' max, log scale) and the exact value against env steps,
    the first two seeds of every Dec-ADQN problem."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = [k for k in sorted(results) if results[k]["algo"] in ("dec_adqn", "neural_dec_adqn")]
    if not keys:
        return None
    fig, axes = plt.subplots(2, len(keys), figsize=(3.2 * len(keys), 5.5), squeeze=False)
    for j, key in enumerate(keys):
        r = results[key]
        for x in r["seeds"][:2]:
            curve = [c for c in x["curve"] if c[1] is not None]
            if not curve:
                continue
            steps = [c[0] for c in curve]
            axes[0][j].semilogy(steps, [max(c[1], 1e-6) for c in curve], label=f"seed {x['seed']}")
            axes[1][j].plot(steps, [c[2] for c in curve], label=f"seed {x['seed']}")
        axes[0][j].axhline(r.get("tol", 0.01) * r["value_scale"], color="k", lw=0.8, ls="--")  # the tolerance
        axes[1][j].axhline(r["optimum"], color="k", lw=0.8, ls="--")  # DAPI's best
        axes[0][j].set_title(f"{r['problem']} {r['algo']}", fontsize=8)
        axes[1][j].set_xlabel("env steps", fontsize=8)
    axes[0][0].set_ylabel("residual (common cells' max)")
    axes[1][0].set_ylabel("exact value J(greedy)")
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    path = out / "residual.png"
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path


def write_readme(out: Path, text: str) -> None:
    """README.md, keeping its hand-written reading of the numbers (KEEP to the end)."""
    readme = out / "README.md"
    old = readme.read_text() if readme.exists() else ""
    if KEEP in old:
        text += "\n" + old[old.index(KEEP):]
    readme.write_text(text)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--problems", nargs="+", default=DEFAULT_PROBLEMS, help="NAME:HORIZON (a shipped problem "
                    "or climb/penalty)")
    ap.add_argument("--algos", nargs="+", default=["dec_adqn", "iql"],
                    choices=["dec_adqn", "iql", *(f"neural_{a}" for a in NEURAL)],
                    help="tabular dec_adqn/iql, or neural_<algo>: the fused trainer on the dpomdp env")
    ap.add_argument("--stable", type=int, default=5, help="neural: snapshots with one greedy policy")
    ap.add_argument("--neural-tol", type=float, default=0.05,
                    help="neural: the residual's tolerance, of the value scale (the tabular rows' is --tol): SGD "
                         "on a rarely taken action's high-variance target keeps its Q a few units off")
    ap.add_argument("--neural-cap-chunks", type=int, default=150, help="neural: the cap, in log chunks")
    ap.add_argument("--neural-eps-chunks", type=int, default=30, help="neural: chunks until eps is at its floor")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--eps-floor", type=float, default=0.1)
    ap.add_argument("--tol", type=float, default=0.01)
    ap.add_argument("--max-episodes", type=int, default=1_000_000)
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    ap.add_argument("--report-only", action="store_true", help="rewrite README and plot from results.json")
    ap.add_argument("--all", action="store_true",
                    help="the whole table of docs/results/theorem1: tabular dec_adqn and iql on "
                         f"{' '.join(TABULAR_ALL)}, every neural algorithm on {' '.join(NEURAL_ALL)} (rows already in "
                         "--out's results.json are kept, so a rerun finishes what is missing)")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    store = args.out / "results.json"
    results = json.loads(store.read_text()) if store.exists() else {}
    command = "python benchmarks/theorem1.py " + " ".join(argv if argv is not None else sys.argv[1:])
    # Every invocation that ran something is named in the README: a resumed table is the work of several.
    log = args.out / "commands.json"
    # docs/results/theorem1's tabular rows were run before this file was kept: their command.
    before = ["python benchmarks/theorem1.py --problems climb:1 penalty:1 dectiger:2 dectiger:3 broadcastChannel:3 "
              "recycling:3 example:2 --seeds 5"] if results and args.out.resolve() == DEFAULT_OUT else []
    commands = json.loads(log.read_text()) if log.exists() else before
    if not args.report_only and command not in commands:
        commands.append(command)
        log.write_text(json.dumps(commands, indent=1))
    command = "`, then `".join(commands)
    started = time.perf_counter()
    plan = ([(p, a) for p in TABULAR_ALL for a in ("dec_adqn", "iql")]
            + [(p, f"neural_{a}") for p in NEURAL_ALL for a in NEURAL]) if args.all else \
        [(p, a) for p in args.problems for a in args.algos]
    for problem, algo in ([] if args.report_only else plan):
        key = f"{problem}/{algo}"
        if key in results:
            print(f"{key}: kept from {store}")
            continue
        print(f"{key}: running", flush=True)
        if algo.startswith("neural_") and problem.split(":")[0] in GAMES:
            print(f"{key}: skipped (a matrix game has no dpomdp file for the neural env)")
            continue
        run = neural_one if algo.startswith("neural_") else one
        results[key] = run(problem, algo.removeprefix("neural_"), args.seeds, args)
        store.write_text(json.dumps(results))
        write_readme(args.out, markdown(results, args, command))
    text = markdown(results, args, command)
    if plot(results, args.out) is not None:
        text += "\n![residual and value against env steps](residual.png)\n\nTop: the residual on the common " \
                "cells (dashed: the tolerance); bottom: the exact value of the greedy policy (dashed: DAPI's best " \
                "of 50 starts), the first two seeds of each problem.\n"
    write_readme(args.out, text)
    print(text)
    print(f"this invocation: {time.perf_counter() - started:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
