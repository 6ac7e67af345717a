# Minutes on a 2-core CPU: small networks, few envs. What `make demo` runs.
base: ../paper/overcooked_v2_cramped_room.yaml
run:
  name: smoke
network:
  hidden: 64
  conv_channels: 16
train:
  total_timesteps: 150000
  num_envs: 16
  num_steps: 16
  burn_in: 8
  buffer_size: 2000
  batch_size: 32
  learning_starts: 2000
  num_epochs: 2
  lr: 1.0e-3
  # RAdam (the paper presets') warms its step size up over hundreds of updates; a run of
  # ~1k updates then barely learns (docs/algorithms.md, measured), so the CPU smoke uses Adam.
  optimizer: adam
  lr_linear_decay: false
  test_interval: 25000
  test_episodes: 8
  log_interval: 5120
env:
  # Keep the shaping bonus near full weight over such a short run.
  rew_shaping_horizon: 1.0e6
per_algo:
  dec_adqn:
    train:
      lr: 1.0e-3
