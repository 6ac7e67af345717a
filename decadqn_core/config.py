"""Typed run configuration loaded from YAML.

Every section is a frozen dataclass; the loader walks the YAML mapping against
the dataclass fields so that an unknown key, a missing required key or a value
of the wrong type fails with the dotted path of the offending key, before any
JAX compilation happens.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path
import types
import typing
from typing import Any, Literal, get_args, get_origin

import yaml


class ConfigError(ValueError):
    """A config value is unknown, missing or of the wrong type; the message names the key."""


ENV_NAMES = ("overcooked_v2", "overcooked", "smax", "matrix_game", "dpomdp")
ALGO_NAMES = ("dec_adqn", "iql", "vdn", "qmix", "qplex")
OVERCOOKED_V2_LAYOUTS = ("cramped_room", "asymm_advantages", "coord_ring", "forced_coord", "counter_circuit")
OVERCOOKED_V1_LAYOUTS = ("cramped_room", "asymm_advantages", "coord_ring", "forced_coord", "counter_circuit")
SMAX_MAPS = (
    "3s_vs_5z", "2s3z", "3s5z_vs_3s6z", "3s5z", "6h_vs_8z",
    "smacv2_5_units", "smacv2_10_units", "5m_vs_6m", "10m_vs_11m", "3m",
)


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    name: str = "overcooked_v2"
    # OvercookedV2 / Overcooked v1
    layout: str = "cramped_room"
    agent_view_size: int = 2
    max_steps: int = 400
    # Shaped reward weight falls linearly from 1 to 0 over this many env steps; 0 disables shaping.
    rew_shaping_horizon: float = 2.5e6
    # SMAX
    map: str = "3m"
    # SMAX and dpomdp: the team reward is multiplied by this (SMAX's x10 is SMAC's scale).
    reward_scale: float = 1.0
    # Appendix D ablations of the SMACv2 maps.
    fix_unit_types: bool = False
    fix_start_positions: bool = False
    # Matrix game: payoff[u_0][u_1], one step, two agents.
    payoff: tuple[tuple[float, ...], ...] = ()
    # dpomdp: a MADP .dpomdp file or a shipped problem's name (dectiger, broadcastChannel,
    # recycling), played for exactly `horizon` steps; `state_time` appends a one-hot time step
    # to the global state (docs/environments.md).
    problem: str = ""
    horizon: int = 0
    state_time: bool = False


@dataclasses.dataclass(frozen=True)
class NetworkConfig:
    hidden: int = 512
    # Output channels of each of the two 3x3 convolutions of the image embedder.
    conv_channels: int = 32
    # One agent network for all agents (JaxMARL and the authors) or one per agent.
    share_agent_params: bool = False
    # Append a one-hot agent id to each agent's observation (SMAX in JaxMARL; needs sharing).
    agent_id: bool = False
    # --- Dec-ADQN's U (docs/algorithms.md: both papers' readings are options) ---
    # Width of U's GRU; 0 means its input width (JaxMARL's ScannedRNN convention, which the
    # paper's counts imply): N*hidden, plus the action embedding when it enters the GRU.
    critic_width: int = 0
    # Widths of U's state and joint-action embedders; 0 means N*hidden (OvercookedV2: 3073).
    critic_state_embed: int = 0
    critic_action_embed: int = 0
    # ReLU after the action embedder (the authors' SMAX U has it, their OvercookedV2 U not).
    action_embed_relu: bool = False
    # Feed the action embedding into U's GRU (the paper's text, the authors' SMAX U) instead
    # of concatenating it after (the authors' OvercookedV2 U, additive in the action).
    action_into_rnn: bool = False
    # Hidden layers of U's mixer (OvercookedV2: 0, one Dense(1); SMAX: 2) and their width
    # (0 means 64*(N+1), the authors' SMAX mixer).
    mixer_layers: int = 0
    mixer_hidden: int = 0
    # U's initialisation: "ours" (orthogonal(1) embedders, flax defaults elsewhere) or
    # "authors" (adqn_rnn322.py: every Dense of U orthogonal(critic_init_scale), the
    # observation embedding's bias 1.0, GRU flax defaults: U starts almost constant).
    critic_init: Literal["ours", "authors"] = "ours"
    critic_init_scale: float = 0.001  # MIXER_INIT_SCALE of the authors' ql_rnn_smax.yaml
    # How the gradient of every GRU over a sequence computes its products (the same function
    # either way, up to float summation order): "per_step", autodiff of the loop, which builds
    # each weight gradient from one thin product per step; "hoisted", the weight and input
    # gradients as single products over all steps (layers.hoisted_gru); "auto" hoists where
    # the batch rows are at most twice the GRU's input width, where that measured faster
    # (docs/benchmarks.md).
    gru_products: Literal["auto", "hoisted", "per_step"] = "auto"


@dataclasses.dataclass(frozen=True)
class AlgoConfig:
    name: str = "dec_adqn"
    # Dec-ADQN: where pi_hat(tau') comes from.
    greedy_from: Literal["online", "target"] = "online"
    # Dec-ADQN, Remark 2: regress Q_i to stop-gradient U(tau, s, u) instead of y.
    variance_reduced: bool = False
    # Dec-ADQN: one optimizer and one gradient clip over the summed U and Q_i losses
    # (default: separate ones, docs/algorithms.md).
    joint_optimizer: bool = False
    # --- the authors' code (kadkola08/JaxMARLADQN), each a named option; docs/algorithms.md ---
    # All of the below (and network.critic_init: authors) at once; a key given explicitly
    # beside it still wins.
    authors_code: bool = False
    # Dec-ADQN: the target U's recurrent history over the taken actions, the greedy action
    # only at the step (ours: U(tau, s, u) with tau the history that happened), or the whole
    # sequence run on the greedy joint actions (adqn_rnn322.py).
    target_u_history: Literal["taken", "greedy"] = "taken"
    # Dec-ADQN: one RAdam state over U and the agents, applied twice per update (U's gradient
    # with the agents' zeroed, then the agents' with U's zeroed), each pass clipped on its own
    # (adqn_rnn322.py): the zeroed half moves on its stale momentum, the step count advances twice.
    authors_optimizer: bool = False
    # Every algorithm's loss: what resets the GRUs over a stored sequence. "first": the step
    # that starts an episode, as acting does; "done": the step that ends one (adqn_rnn322.py
    # feeds a step's `dones` to the agents' and U's ScannedRNN in training while its rollout
    # resets on the previous step's: off by one against acting).
    recurrent_reset: Literal["first", "done"] = "first"
    # Every algorithm's loss: a step that ends by the time limit alone. "masked": no TD target
    # (its successor in the sequence is the next episode's reset observation); "terminal":
    # target r, as if the episode had ended there (JaxMARL's and the authors' `dones`).
    time_limit: Literal["masked", "terminal"] = "masked"
    # QPLEX: PyTorch-default initialisation (the QPLEX reference) or orthogonal(1) everywhere
    # (the authors' qplex_rnn2.py), and the target mixer's max_i Q_i from the target network
    # (the reference) or the online one (qplex_rnn2.py).
    qplex_init: Literal["reference", "authors"] = "reference"
    # Dec-ADQN: "half_sum" (1/2 MSE for U and each Q_i, the agents' summed) or "mean" (plain
    # MSE for U, the agents' MSE averaged over agents: adqn_rnn322.py).
    loss_norm: Literal["half_sum", "mean"] = "half_sum"
    qplex_target_max: Literal["target", "online"] = "target"
    # Every algorithm's Bellman target: what cuts the bootstrap of step t. "own_step": step
    # t's own end of episode. "previous_step": whether step t *began* an episode, the
    # authors' qplex_rnn2.py (its stored `dones` are the previous step's, and its target
    # multiplies by 1 - dones[:-1]): an episode's last step bootstraps from the next
    # episode's first state and each first step's bootstrap is cut, off by one.
    done_mask: Literal["own_step", "previous_step"] = "own_step"
    # QMIX, QPLEX: one optimizer state and one gradient clip over agents and mixer
    # ("shared"), or each its own over the one joint loss ("own", qplex_rnn2.py's `tx` and
    # `tx_mixer`). Adam's and RAdam's moments are per parameter, so the two differ in the
    # clip: with "own" a large mixer gradient no longer shrinks the agents' step.
    mixer_optimizer: Literal["shared", "own"] = "shared"
    # Baselines: select the next action with the online agent, evaluate it with the target.
    double_q: bool = True
    # QMIX
    mixer_embed_dim: int = 64
    hypernet_hidden: int = 256
    mixer_init_scale: float = 0.001
    # QPLEX (dmaq_general of the QPLEX reference code; its SMAC settings reproduce Table 3)
    qplex_num_kernel: int = 10
    qplex_adv_hypernet_layers: int = 3
    qplex_adv_hypernet_embed: int = 64
    qplex_hypernet_embed: int = 64


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    total_timesteps: int = 5_000_000
    num_envs: int = 16
    # Env steps per rollout; each env's rollout becomes one stored sequence.
    num_steps: int = 32
    # Steps replayed before the loss at the start of each sequence (R2D2 burn-in).
    burn_in: int = 0
    # Reset every env at the start of every rollout (JaxMARL's QLearning scripts): each stored
    # sequence is num_steps long and starts at an episode's first step.
    reset_every_rollout: bool = False
    buffer_size: int = 10_000
    batch_size: int = 128
    eps_start: float = 1.0
    eps_finish: float = 0.05
    # Fraction of all updates over which epsilon decays linearly.
    eps_decay: float = 0.1
    learning_starts: int = 1000
    max_grad_norm: float = 1.0
    target_update_interval: int = 10
    tau: float = 1.0
    num_epochs: int = 4
    lr: float = 7e-5
    lr_linear_decay: bool = True
    optimizer: Literal["adam", "radam"] = "adam"
    adam_eps: float = 1e-8
    gamma: float = 0.99
    seed: int = 0
    # Greedy test episodes every this many env steps (0 disables).
    test_interval: int = 50_000
    test_episodes: int = 16
    # > 0: each test also plays the same episodes ε-greedy at this ε (test_eps_* columns),
    # beside the greedy test; a greedy policy on a deterministic layout plays one episode in
    # every env, and a stall there reads 0 (docs/testing.md). 0: greedy only (the paper's test).
    test_eps: float = 0.0
    log_interval: int = 10_000
    # Independent seeds (seed, seed+1, ...) trained in one fused program, vmapped (JaxMARL's
    # NUM_SEEDS): each gets its own run directory and curves. Fused mode only.
    num_seeds: int = 1
    # How the fused trainer runs the iterations between two log rows: "scan" as one jitted
    # lax.scan, "host" as one jitted call per rollout and per update. "auto": scan, except on
    # XLA:CPU with convolutions, whose gradients run ~10x slower inside a loop there.
    loop: Literal["auto", "scan", "host"] = "auto"
    # A process whose loop makes no progress for this many seconds (a fused chunk or test, a
    # learner's update or wait, an actor's rollout) dumps its stacks and exits 70
    # (decadqn_core/watchdog.py); 0 disables. Covers the first chunk's compile: minutes.
    watchdog_s: float = 900.0
    # Fused runs: also save the learner state (checkpoints/learner/) every this many env steps
    # (0: at the end and at a stop only); the newest two are kept.
    save_interval: int = 0


@dataclasses.dataclass(frozen=True)
class RunConfig:
    name: str = "run"
    run_dir: str = "runs"
    progress_bar: bool = True  # shown only when stdout and stderr are a terminal (decadqn_core/progress.py)


@dataclasses.dataclass(frozen=True)
class LoggingConfig:
    """Extra sinks for the curve rows (curves.jsonl is always written); decadqn_core.loggers."""
    wandb: bool = False
    wandb_project: str = "decadqn"
    wandb_entity: str = ""  # "": the logged-in user's default entity
    # Offline by default: nothing leaves the machine unless asked (`wandb sync` uploads later).
    wandb_mode: Literal["offline", "online", "disabled"] = "offline"
    wandb_dir: str = ""  # "": the run directory (W&B adds its own wandb/ folder inside)
    tensorboard: bool = False
    tensorboard_dir: str = ""  # "": <run dir>/tensorboard


@dataclasses.dataclass(frozen=True)
class Config:
    env: EnvConfig = EnvConfig()
    network: NetworkConfig = NetworkConfig()
    algo: AlgoConfig = AlgoConfig()
    train: TrainConfig = TrainConfig()
    run: RunConfig = RunConfig()
    logging: LoggingConfig = LoggingConfig()
    # Sections owned by the distributed services; kept as plain mappings so that the core
    # does not depend on them, validated by the services that read them.
    services: dict = dataclasses.field(default_factory=dict)


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp))


def _coerce(value: Any, tp: Any, path: str) -> Any:
    origin = get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{path}: expected a mapping, got {type(value).__name__}")
        return build_typed(tp, value, path)
    if origin is Literal:
        choices = get_args(tp)
        if value not in choices:
            raise ConfigError(f"{path}: {value!r} is not one of {list(choices)}")
        return value
    if origin in (typing.Union, types.UnionType):
        for arg in get_args(tp):
            try:
                return _coerce(value, arg, path)
            except ConfigError:
                continue
        raise ConfigError(f"{path}: {value!r} matches none of {get_args(tp)}")
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{path}: expected a list, got {type(value).__name__}")
        args = get_args(tp)
        inner = args[0] if args else Any
        return tuple(_coerce(v, inner, f"{path}[{i}]") for i, v in enumerate(value))
    if tp is Any or tp is dict:
        if tp is dict and not isinstance(value, dict):
            raise ConfigError(f"{path}: expected a mapping, got {type(value).__name__}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{path}: expected true/false, got {value!r}")
        return value
    if tp in (int, float) and isinstance(value, str):
        # YAML 1.1 reads "5.0e6" (no exponent sign) as a string; take it as the number it spells.
        try:
            value = float(value)
        except ValueError:
            pass
    if tp is int:
        # Accept integral floats (1.0e6) for step counts.
        if isinstance(value, bool) or not isinstance(value, (int, float)) or float(value) != int(value):
            raise ConfigError(f"{path}: expected an integer, got {value!r}")
        return int(value)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{path}: expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{path}: expected a string, got {value!r}")
        return value
    raise ConfigError(f"{path}: unsupported type {_type_name(tp)}")


def build_typed(cls: type, data: dict, path: str = "") -> Any:
    """A frozen dataclass `cls` from a mapping, every key and value checked against its type
    hints; errors name the dotted key under `path`. Public: services build their own
    config sections (services:, a sweep file) with the same strictness."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        where = f"{path}." if path else ""
        raise ConfigError(
            f"unknown key {where}{unknown[0]} (valid keys{' of ' + path if path else ''}: {sorted(names)})"
        )
    kwargs = {}
    for name, value in data.items():
        kwargs[name] = _coerce(value, hints[name], f"{path}.{name}" if path else name)
    obj = cls(**kwargs)
    return obj


def validate(cfg: Config) -> Config:
    """Cross-field checks that need more than one key; every message names a key."""
    e, t, a = cfg.env, cfg.train, cfg.algo
    if e.name not in ENV_NAMES:
        raise ConfigError(f"env.name: unknown environment {e.name!r}; valid choices: {list(ENV_NAMES)}")
    if e.name == "overcooked_v2" and e.layout not in OVERCOOKED_V2_LAYOUTS:
        raise ConfigError(f"env.layout: unknown layout {e.layout!r}; valid choices: {list(OVERCOOKED_V2_LAYOUTS)}")
    if e.name == "overcooked" and e.layout not in OVERCOOKED_V1_LAYOUTS:
        raise ConfigError(f"env.layout: unknown layout {e.layout!r}; valid choices: {list(OVERCOOKED_V1_LAYOUTS)}")
    if e.name == "smax" and e.map not in SMAX_MAPS:
        raise ConfigError(f"env.map: unknown map {e.map!r}; valid choices: {list(SMAX_MAPS)}")
    if e.name == "smax" and (e.fix_unit_types or e.fix_start_positions) and not e.map.startswith("smacv2"):
        raise ConfigError("env.fix_unit_types/fix_start_positions: only the smacv2_* maps are randomised")
    if e.name == "matrix_game":
        if len(e.payoff) == 0 or len({len(r) for r in e.payoff}) != 1 or len(e.payoff[0]) == 0:
            raise ConfigError("env.payoff: expected a non-empty rectangular table payoff[u_0][u_1]")
    if e.name == "dpomdp":
        if not e.problem:
            raise ConfigError("env.problem: required for env.name: dpomdp (a shipped problem such as "
                              "dectiger, or a path to a .dpomdp file)")
        if e.horizon < 1:
            raise ConfigError(f"env.horizon: must be >= 1 for env.name: dpomdp, got {e.horizon}")
    if not 0.0 <= t.test_eps <= 1.0:
        raise ConfigError(f"train.test_eps: must be in [0, 1], got {t.test_eps}")
    if a.name not in ALGO_NAMES:
        raise ConfigError(f"algo.name: unknown algorithm {a.name!r}; valid choices: {list(ALGO_NAMES)}")
    for key in ("num_envs", "num_steps", "buffer_size", "batch_size", "num_epochs", "target_update_interval"):
        if getattr(t, key) < 1:
            raise ConfigError(f"train.{key}: must be >= 1, got {getattr(t, key)}")
    if t.buffer_size < t.batch_size:
        raise ConfigError(f"train.buffer_size: {t.buffer_size} sequences cannot fill a batch of "
                          f"train.batch_size={t.batch_size}; learning would never start")
    if t.burn_in < 0 or t.burn_in >= t.num_steps:
        raise ConfigError(f"train.burn_in: must be in [0, num_steps), got {t.burn_in}")
    if t.reset_every_rollout and t.burn_in:
        raise ConfigError("train.burn_in: must be 0 with train.reset_every_rollout: every sequence starts at an "
                          f"episode's first step, so there is no history to replay (got {t.burn_in})")
    n = cfg.network
    if n.agent_id and not n.share_agent_params:
        raise ConfigError("network.agent_id: the one-hot id tells apart agents that share one network; "
                          "set network.share_agent_params: true as well")
    for key in ("critic_width", "critic_state_embed", "critic_action_embed", "mixer_layers", "mixer_hidden"):
        if getattr(n, key) < 0:
            raise ConfigError(f"network.{key}: must be >= 0, got {getattr(n, key)}")
    if t.save_interval < 0:
        raise ConfigError(f"train.save_interval: must be >= 0 env steps (0: at the end only), got {t.save_interval}")
    if t.watchdog_s < 0:
        raise ConfigError(f"train.watchdog_s: must be >= 0 (0 disables the stall watchdog), got {t.watchdog_s}")
    if t.num_seeds < 1:
        raise ConfigError(f"train.num_seeds: must be >= 1, got {t.num_seeds}")
    if a.mixer_optimizer == "own" and a.name not in ("qmix", "qplex"):
        raise ConfigError(f"algo.mixer_optimizer: 'own' gives a mixer its own optimizer state and clip; {a.name} "
                          "has no mixer (qmix, qplex)")
    if a.authors_optimizer and a.joint_optimizer:
        raise ConfigError("algo.authors_optimizer: one optimizer state applied twice, with joint_optimizer's one "
                          "pass over the summed loss: choose one")
    if not n.critic_init_scale > 0:
        raise ConfigError(f"network.critic_init_scale: must be > 0, got {n.critic_init_scale}")
    if not 0.0 < t.gamma <= 1.0:
        raise ConfigError(f"train.gamma: must be in (0, 1], got {t.gamma}")
    if not 0.0 < t.tau <= 1.0:
        raise ConfigError(f"train.tau: must be in (0, 1], got {t.tau}")
    if t.lr <= 0:
        raise ConfigError(f"train.lr: must be > 0, got {t.lr}")
    if cfg.network.hidden < 1:
        raise ConfigError(f"network.hidden: must be >= 1, got {cfg.network.hidden}")
    return cfg


def from_dict(data: dict) -> Config:
    """Build and validate a Config. A top-level `per_algo: {ALGO: {section: {...}}}` mapping is
    merged in for the chosen algorithm (e.g. the paper's higher Dec-ADQN learning rate)."""
    if not isinstance(data, dict):
        raise ConfigError(f"config: expected a mapping at the top level, got {type(data).__name__}")
    data = dict(data)
    per_algo = data.pop("per_algo", None) or {}
    if not isinstance(per_algo, dict):
        raise ConfigError("per_algo: expected a mapping from algorithm name to overrides")
    for name in per_algo:
        if name not in ALGO_NAMES:
            raise ConfigError(f"per_algo.{name}: unknown algorithm; valid choices: {list(ALGO_NAMES)}")
    algo_section = data.get("algo")
    algo = (algo_section or {}).get("name", AlgoConfig.name) if isinstance(algo_section, dict) else AlgoConfig.name
    if algo in per_algo:
        data = _deep_merge(data, per_algo[algo])
    # After the per_algo merge: a preset may turn the authors' code on for one algorithm.
    algo_section = data.get("algo")
    if isinstance(algo_section, dict) and algo_section.get("authors_code") is True:
        data = _deep_merge(authors_code(algo), data)
    return validate(build_typed(Config, data))


# What algo.authors_code sets: the authors' choices where ours differ (docs/algorithms.md).
AUTHORS_CODE = {"network": {"critic_init": "authors"},
                "algo": {"target_u_history": "greedy", "authors_optimizer": True, "loss_norm": "mean",
                         "qplex_init": "authors", "qplex_target_max": "online", "recurrent_reset": "done",
                         "time_limit": "terminal"}}
# Their QPLEX script (qplex_rnn2.py) is not their Dec-ADQN one: its GRUs reset on the stored
# previous-step dones, as acting does, and its target is cut by them (done_mask).
AUTHORS_QPLEX = {"algo": {"recurrent_reset": "first", "done_mask": "previous_step", "mixer_optimizer": "own"}}


def authors_code(algo: str) -> dict:
    """What algo.authors_code sets for this algorithm (docs/algorithms.md)."""
    return _deep_merge(AUTHORS_CODE, AUTHORS_QPLEX) if algo == "qplex" else AUTHORS_CODE


def _deep_merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _deep_merge(out[k], v)
        else:
            out[k] = v
    return out


def load_yaml_dict(path: str | Path) -> dict:
    """Read a YAML config, following `base:` (a path relative to the file) for presets."""
    path = Path(path)
    if not path.exists():
        raise ConfigError(f"config file {path} does not exist")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML: {exc}") from exc
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level")
    base = data.pop("base", None)
    if base is not None:
        data = _deep_merge(load_yaml_dict(path.parent / base), data)
    return data


def parse_override(text: str) -> dict:
    """`train.lr=1e-3` -> {"train": {"lr": 0.001}} (the value is parsed as YAML)."""
    if "=" not in text:
        raise ConfigError(f"override {text!r}: expected KEY=VALUE, e.g. train.lr=1e-3")
    key, raw = text.split("=", 1)
    value = yaml.safe_load(raw)
    out: dict = {}
    cur = out
    parts = key.strip().split(".")
    for p in parts[:-1]:
        cur = cur.setdefault(p, {})
    cur[parts[-1]] = value
    return out


def load(path: str | Path, overrides: list[str] | tuple[str, ...] = ()) -> Config:
    data = load_yaml_dict(path)
    explicit: dict = {}
    for ov in overrides:
        explicit = _deep_merge(explicit, parse_override(ov))
    data = _deep_merge(data, explicit)
    cfg = from_dict(data)
    # A value given on the command line wins over the preset's per_algo block.
    return from_dict(_deep_merge(to_dict(cfg), explicit)) if explicit else cfg


def to_dict(cfg: Config) -> dict:
    return dataclasses.asdict(cfg)


def replace(cfg: Config, **sections: dict) -> Config:
    """Return cfg with some fields of some sections replaced, validated again."""
    data = to_dict(cfg)
    for sec, vals in sections.items():
        data = _deep_merge(data, {sec: vals})
    return from_dict(data)
