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
# Dec-ADQN as ours here, not the paper presets' authors_code: the authors' optimizer applies
# one step twice, which helps at their RAdam 5e-5 but sits on Adam 1e-3 here; measured at
# these settings (docs/results/README.md, "Dec-ADQN's SMAX rows again"): 3m greedy win rate
# 42.7% (31, 52, 45) ours against 28.6% (27, 48, 11) with authors_code, and one local run of
# tests/services/test_local_e2e.py that ended at the random policy's return.
per_algo:
  dec_adqn:
    algo:
      authors_code: false
