# The paper's OvercookedV2 experiment (Figure 2, Table 2): 5 algorithms x the 5 classic
# layouts x 5 seeds = 125 runs of the Table 1 presets (5e6 env steps each). Reported:
# greedy test (sparse) return, mean ± standard error over the seeds (`decadqn report`).
#
#   ray job submit --runtime-env deploy/ray/runtime_env.yaml --working-dir . -- \
#     python -m services.cli sweep configs/sweeps/paper_overcooked_v2.yaml --out /shared/sweeps/overcooked_v2
name: paper_overcooked_v2
algorithms: [dec_adqn, iql, vdn, qmix, qplex]
seeds: [0, 1, 2, 3, 4]
environments:
  cramped_room: overcooked_v2/cramped_room
  asymm_advantages: overcooked_v2/asymm_advantages
  coord_ring: overcooked_v2/coord_ring
  forced_coord: overcooked_v2/forced_coord
  counter_circuit: overcooked_v2/counter_circuit
# The presets carry Table 1 and Appendix E (Dec-ADQN's higher learning rate); nothing to override.
overrides: {}
mode: fused
# One fused run per GPU is the fastest way through the sweep (docs/design.md: fused mode is the
# reference for speed); on CPUs only, set --num-gpus 0 --num-cpus 2.
resources:
  num_cpus: 2
  num_gpus: 1
concurrency: 0
