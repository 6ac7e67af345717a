# Dec-Tiger (MADP's dectiger.dpomdp) at horizon 3 as a JAX environment, small enough to train
# in seconds on a CPU; benchmarks/neural_vs_exact.py trains every algorithm from this preset
# (other problems and horizons by --set env.problem=... env.horizon=...) and evaluates each
# learned greedy policy exactly (docs/results/dpomdp.md).
env:
  name: dpomdp
  problem: dectiger
  horizon: 3
run:
  name: smoke
network:
  hidden: 32
  # Dec-ADQN's U with one hidden mixer layer: Dec-Tiger's reward depends on the hidden state
  # and the joint action together, which the additive U (mixer_layers 0: f(history) + g(state)
  # + sum_i h_i(u_i)) cannot represent (its L_U plateaus; docs/results/dpomdp.md has both).
  mixer_layers: 1
algo:
  mixer_embed_dim: 16
  hypernet_hidden: 32
  qplex_hypernet_embed: 32
  qplex_adv_hypernet_embed: 32
train:
  total_timesteps: 40000
  num_envs: 16
  num_steps: 6             # two Dec-Tiger h3 episodes per rollout
  buffer_size: 2000
  batch_size: 32
  learning_starts: 960
  num_epochs: 2
  lr: 3.0e-3
  lr_linear_decay: false
  eps_decay: 0.5
  eps_finish: 0.02
  gamma: 1.0               # the finite-horizon objective is undiscounted (the published optima are)
  target_update_interval: 10
  test_interval: 20000     # (the benchmark turns tests off: it evaluates the greedy policy exactly)
  test_episodes: 256
  log_interval: 9600
