# The climbing game (Claus & Boutilier): a one-step cooperative matrix game with a
# miscoordination trap around its optimum (11).
env:
  name: matrix_game
  payoff: [[11, -30, 0], [-30, 7, 6], [0, 0, 5]]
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
