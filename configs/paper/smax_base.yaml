# Table 1 of the paper, SMAX column. Per-map presets set env.map on top of this.
env:
  name: smax
  reward_scale: 10.0
  rew_shaping_horizon: 0
network:
  hidden: 512
  # JaxMARL and the authors: one agent network for all agents, told apart by a one-hot id.
  share_agent_params: true
  agent_id: true
  # U as the authors' SMAX variant (Table 3's mixer sizes): Dense(256)+ReLU action embedding
  # into the GRU with the N x hidden observation embeddings, Dense(256) state embedding,
  # mixer Dense(64(N+1)) -> ReLU -> Dense(64(N+1)) -> ReLU -> Dense(1).
  action_into_rnn: true
  action_embed_relu: true
  critic_state_embed: 256
  critic_action_embed: 256
  mixer_layers: 2
# Dec-ADQN as the authors' code that made the paper's SMAX curves (adqn_rnn322.py): every one
# of its choices at once (U near-constant at init, the greedy-history target, one RAdam state
# applied twice, their loss scales). At their settings, SMAX 3m, 3 seeds, 300k env steps, the
# training return is 0.51 with all of them against 0.22 with ours and 0.33-0.35 with either of
# the two that matter most alone (docs/algorithms.md, "Why the authors' Dec-ADQN learned more";
# benchmarks/authors_ablation.py), and their resets and time limit (benchmarks/authors_loss_check.py: with
# them our update is theirs). `--set algo.authors_code=false` plus the keys of
# decadqn_core.config.AUTHORS_CODE at their defaults gives ours.
per_algo:
  dec_adqn:
    algo:
      authors_code: true
algo:
  name: dec_adqn
  mixer_embed_dim: 64
  hypernet_hidden: 256
  mixer_init_scale: 0.001
train:
  total_timesteps: 1.0e7
  num_envs: 16
  num_steps: 128
  buffer_size: 5000
  batch_size: 32
  eps_start: 1.0
  eps_finish: 0.05
  eps_decay: 0.1
  learning_starts: 10000
  max_grad_norm: 10.0
  target_update_interval: 10
  tau: 1.0
  num_epochs: 8
  lr: 5.0e-5
  lr_linear_decay: false
  optimizer: radam         # JaxMARL's and the authors' optimizer
  # JaxMARL resets every env at every rollout: each 128-step sequence starts with an
  # episode (SMAX episodes last at most 100 steps), so U sees every episode from its start.
  reset_every_rollout: true
  gamma: 0.99
  test_interval: 100000
  test_episodes: 512       # JaxMARL's TEST_NUM_ENVS: one greedy episode per env
  log_interval: 20480
