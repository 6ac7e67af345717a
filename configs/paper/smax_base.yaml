# Table 1 of the paper, SMAX column. Per-map presets set env.map on top of this.
env:
  name: smax
  reward_scale: 10.0
  rew_shaping_horizon: 0
network:
  hidden: 512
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
  gamma: 0.99
  test_interval: 100000
  test_episodes: 32
  log_interval: 20480
