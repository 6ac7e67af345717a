# docs/results/: a CPU-scale reproduction of the paper's comparison, sized for about two
# hours on a 2-core machine: the 5 algorithms x 3 seeds on two matrix games, two SMAX maps
# and one OvercookedV2 layout, with the smoke presets' small networks (hidden 64).
#
#   decadqn sweep configs/sweeps/results_cpu.yaml --out runs/sweeps/results_cpu --local-cpus 2
#   decadqn report runs/sweeps/results_cpu --out docs/results/cpu
name: results_cpu
algorithms: [dec_adqn, iql, vdn, qmix, qplex]
seeds: [0, 1, 2]
environments:
  climb:
    config: smoke/matrix_climb
  penalty:
    config: smoke/matrix_penalty
  3m:
    config: smoke/smax_3m
    overrides:
      train.total_timesteps: 100000
      train.test_interval: 20000
      train.test_episodes: 64
  cramped_room:
    config: smoke/overcooked_v2_cramped_room
    overrides:
      train.test_episodes: 16
      # A greedy policy on this deterministic layout plays one episode in every env; the
      # ε-test (ε = the behaviour policy's final 0.05) is reported beside it (docs/testing.md).
      train.test_eps: 0.05
  2s3z:
    config: smoke/smax_3m
    overrides:
      env.map: 2s3z
      train.total_timesteps: 100000
      train.test_interval: 20000
      train.test_episodes: 64
mode: fused
concurrency: 2
resources:
  num_cpus: 1
