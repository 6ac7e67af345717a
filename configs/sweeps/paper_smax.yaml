# The paper's SMAX experiment (Figure 3, Table 3): 5 algorithms x its 9 maps x 5 seeds =
# 225 runs of the Table 1 presets (1e7 env steps each, reward scale 10). Reported: greedy
# test win rate, mean ± standard error over the seeds (`decadqn report`). The SMACv2
# stochasticity ablation (Appendix D) is its own sweep: paper_smax_ablation.yaml.
name: paper_smax
algorithms: [dec_adqn, iql, vdn, qmix, qplex]
seeds: [0, 1, 2, 3, 4]
environments:
  3s_vs_5z: smax/3s_vs_5z
  2s3z: smax/2s3z
  3s5z_vs_3s6z: smax/3s5z_vs_3s6z
  3s5z: smax/3s5z
  6h_vs_8z: smax/6h_vs_8z
  smacv2_5_units: smax/smacv2_5_units
  smacv2_10_units: smax/smacv2_10_units
  5m_vs_6m: smax/5m_vs_6m
  10m_vs_11m: smax/10m_vs_11m
overrides: {}
mode: fused
resources:
  num_cpus: 2
  num_gpus: 1
concurrency: 0
