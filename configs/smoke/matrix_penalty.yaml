# The penalty game (Claus & Boutilier 1998, k = -100): two optima (10) whose
# miscoordination costs k, and a safe action pair worth 2 that independent learners drift to.
env:
  name: matrix_game
  payoff: [[10, 0, -100], [0, 2, 0], [-100, 0, 10]]
  rew_shaping_horizon: 0
run:
  name: smoke
network:
  hidden: 16
train:
  total_timesteps: 20000
  num_envs: 16
  num_steps: 8
  buffer_size: 500
  batch_size: 32
  learning_starts: 256
  num_epochs: 2
  lr: 3.0e-3
  lr_linear_decay: false
  test_interval: 10000
  test_episodes: 8
  log_interval: 5000
