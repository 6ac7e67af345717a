# Table 1 of the paper, OvercookedV2 column. Per-layout presets set env.layout on top of this.
env:
  name: overcooked_v2
  agent_view_size: 2        # the paper's partial observability
  max_steps: 400
  rew_shaping_horizon: 2.5e6
network:
  hidden: 512
  conv_channels: 32
  # JaxMARL and the authors: one agent network for both agents, no agent id.
  share_agent_params: true
algo:
  name: dec_adqn
  mixer_embed_dim: 64
  hypernet_hidden: 256
  mixer_init_scale: 0.001
train:
  total_timesteps: 5.0e6
  num_envs: 16
  num_steps: 32
  buffer_size: 10000
  batch_size: 128
  eps_start: 1.0
  eps_finish: 0.05
  eps_decay: 0.1
  learning_starts: 1000
  max_grad_norm: 1.0
  target_update_interval: 10
  tau: 1.0
  num_epochs: 4
  lr: 7.0e-5
  lr_linear_decay: true
  optimizer: radam         # JaxMARL's and the authors' optimizer
  # 400-step episodes continue across rollouts; U's recurrent state starts at zero in every
  # sequence (actors have no U), so 16 burn-in steps rebuild it before the 32 with a loss.
  burn_in: 16
  gamma: 0.99
  test_interval: 50000
  test_episodes: 512       # JaxMARL's TEST_NUM_ENVS: one greedy episode per env
  log_interval: 20480
# Appendix E: Dec-ADQN uses a higher learning rate on OvercookedV2; baselines keep 7e-5.
per_algo:
  dec_adqn:
    train:
      lr: 5.0e-4
