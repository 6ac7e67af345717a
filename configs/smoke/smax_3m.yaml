base: ../paper/smax_3m.yaml
run:
  name: smoke
network:
  hidden: 64
train:
  total_timesteps: 100000
  num_envs: 8
  num_steps: 128           # episode-aligned rollouts must outlast an episode (<= 100 steps)
  buffer_size: 1000
  batch_size: 32
  learning_starts: 2000
  num_epochs: 2
  lr: 1.0e-3
  # RAdam (the paper presets') warms its step size up over hundreds of updates; a run of
  # ~1k updates then barely learns (docs/algorithms.md, measured), so the CPU smoke uses Adam.
  optimizer: adam
  test_interval: 25000
  test_episodes: 16
  log_interval: 4096
