# Do the authors' variants matter? Dec-ADQN on SMAX 3m and 2s3z at smoke scale (CPU), our
# defaults against `algo.authors_code: true` (U's initialisation, the target U's history on
# greedy actions, one optimizer state applied twice; docs/algorithms.md), 3 seeds each.
# Each variant is an "environment" of its own, so that `decadqn report` puts the two side
# by side with their IQM and bootstrap intervals. On 2 CPUs one 3m run takes ~6 min.
#
#   decadqn sweep configs/sweeps/authors_variants_smax.yaml --out runs/sweeps/authors_variants_smax
#   decadqn report runs/sweeps/authors_variants_smax
name: authors_variants_smax
algorithms: [dec_adqn]
seeds: [0, 1, 2]
environments:
  3m:
    config: smoke/smax_3m
  3m_authors:
    config: smoke/smax_3m
    overrides: {algo.authors_code: true}
  2s3z:
    config: smoke/smax_3m
    overrides: {env.map: 2s3z}
  2s3z_authors:
    config: smoke/smax_3m
    overrides: {env.map: 2s3z, algo.authors_code: true}
overrides:
  train.total_timesteps: 50000
  train.test_interval: 10000
mode: fused
concurrency: 1
resources:
  num_cpus: 1
  num_gpus: 0
