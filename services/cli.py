"""`decadqn` command line: one subcommand per role or tool, each parsing its own flags."""
from __future__ import annotations

import importlib
import sys

# subcommand -> (module, function, one-line help); imported only when chosen so that
# `decadqn tabular` does not pay for Ray or gRPC.
COMMANDS = {
    "train": ("services.launch.train_cli", "main", "train an algorithm (--mode fused|local|cluster)"),
    "params": ("decadqn_core.networks.param_table", "main", "per-component parameter counts"),
    "tabular": ("decadqn_core.tabular.cli", "main", "exact decentralized asymmetric policy iteration on a .dpomdp"),
    "replay": ("services.replay.cli", "main", "run the replay service standalone"),
    "eval": ("services.launch.eval_cli", "main", "the greedy policy of a saved run on N seeded test episodes"),
    "render": ("services.launch.render_cli", "main", "greedy episodes of a saved run: a GIF (SMAX) or a text trace"),
    "sweep": ("services.launch.sweep", "main", "algorithms x environments x seeds over a Ray cluster"),
    "report": ("services.observe.report", "main", "learning-curve plots and result tables of a sweep directory"),
}


def _usage() -> str:
    lines = ["usage: decadqn COMMAND [options]", "", "commands:"]
    lines += [f"  {name:<10} {help_}" for name, (_, _, help_) in COMMANDS.items()]
    lines += ["", "`decadqn COMMAND --help` lists a command's options."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"decadqn: unknown command {name!r}; valid choices: {list(COMMANDS)}", file=sys.stderr)
        return 2
    module, func, _ = COMMANDS[name]
    result = getattr(importlib.import_module(module), func)(rest)
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(main())
