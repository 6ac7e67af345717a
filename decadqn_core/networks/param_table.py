"""`decadqn params`: per-component parameter counts, like the paper's Tables 2 and 3.

Shapes come from `jax.eval_shape`, so even the paper-size networks cost no memory here.
JAX, the environments and the networks are imported once the config is known to be good:
a mistyped preset is refused in a fraction of a second, not after JAX's import.
"""
from __future__ import annotations

import argparse
import json
import math
import sys

from decadqn_core import config as C
from decadqn_core import presets


def _count(tree) -> int:
    import jax

    return sum(math.prod(x.shape) for x in jax.tree_util.tree_leaves(tree))


def _top(params: dict) -> dict:
    inner = params.get("params", params)
    return {k: _count(v) for k, v in inner.items()}


def count_params(cfg: C.Config) -> dict:
    """{'agent': {component: n, 'total': n}, 'critic': {...} (empty for IQL/VDN)} for ONE agent."""
    import jax

    from decadqn_core.envs import make_env
    from decadqn_core.update import build

    spec = make_env(cfg.env).spec
    learner = build(cfg, spec)
    shapes = jax.eval_shape(learner.init, jax.random.PRNGKey(0))
    return counts_of(shapes.params, cfg, spec.name, spec.num_agents)


def counts_of(params: dict, cfg: C.Config, env: str, num_agents: int) -> dict:
    """count_params' table from a run's parameters (or their shapes), without building anything:
    what a run writes beside its checkpoint (param_counts.json) so that `decadqn report` need
    not import JAX to count."""
    agent = _top(params["agent"])
    if not cfg.network.share_agent_params:
        agent = {k: v // num_agents for k, v in agent.items()}
    agent["total"] = sum(agent.values())
    critic = _top(params["critic"]) if params["critic"] else {}
    if critic:
        critic["total"] = sum(critic.values())
    return {"env": env, "algo": cfg.algo.name, "num_agents": num_agents, "agent": agent, "critic": critic}


def _fmt(n: int) -> str:
    return f"{n:,}" + (f"  ({n / 1e6:.1f}M)" if n >= 100_000 else "")


def format_table(counts: dict) -> str:
    critic_name = {"dec_adqn": "centralized critic U", "qmix": "QMIX mixer", "qplex": "QPLEX mixer"}.get(
        counts["algo"], "mixer")
    lines = [f"{counts['algo']} on {counts['env']} ({counts['num_agents']} agents)", "",
             "| network | component | parameters |", "|---|---|---|"]
    for comp, n in counts["agent"].items():
        lines.append(f"| individual agent (each) | {comp} | {_fmt(n)} |")
    for comp, n in counts["critic"].items():
        lines.append(f"| {critic_name} | {comp} | {_fmt(n)} |")
    if not counts["critic"]:
        lines.append("| (none) | no mixer: the team value is built from the agents alone | 0 |")
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="decadqn params", description=__doc__)
    ap.add_argument("--env", required=True, help="a preset (cramped_room, smax/3m, 2s3z, ...) or a YAML path")
    ap.add_argument("--algo", default=None, help=f"one of {list(C.ALGO_NAMES)} (default: the preset's)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("overrides", nargs="*", help="KEY=VALUE config overrides, e.g. network.hidden=64")
    args = ap.parse_args(argv)
    try:
        overrides = list(args.overrides) + ([f"algo.name={args.algo}"] if args.algo else [])
        cfg = C.load(presets.resolve(args.env), overrides)
    except C.ConfigError as exc:
        print(f"decadqn params: {exc}", file=sys.stderr)
        return 2
    counts = count_params(cfg)
    print(json.dumps(counts) if args.json else format_table(counts))
    return 0
