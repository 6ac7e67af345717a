# The CI sweep: 2 algorithms x 1 environment x 2 seeds of the climbing-game smoke preset,
# a few thousand env steps each (about a minute for all four on 2 CPUs).
#
#   decadqn sweep configs/sweeps/ci.yaml --out /tmp/ci-sweep && decadqn report /tmp/ci-sweep
name: ci
algorithms: [dec_adqn, vdn]
seeds: [0, 1]
environments:
  climb:
    config: smoke/matrix_climb
overrides:
  train.total_timesteps: 3000
  train.test_interval: 1000
  train.log_interval: 512
concurrency: 2
# Each algorithm's two seeds train as one vmapped task (docs/sweeps.md, packed seeds): two
# processes to start and compile instead of four, with the four runs' directories as before.
pack_seeds: 2
resources:
  num_cpus: 1
