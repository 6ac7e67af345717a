# The paper's stochasticity ablation on the SMACv2 maps (Appendix D): unit types fixed,
# start positions fixed, both, and the randomised original, for 5 algorithms x 5 seeds
# (2 maps x 4 variants x 5 x 5 = 200 runs). The randomised variants repeat two maps of
# paper_smax.yaml so that this sweep's report compares the four variants on its own.
name: paper_smax_ablation
algorithms: [dec_adqn, iql, vdn, qmix, qplex]
seeds: [0, 1, 2, 3, 4]
environments:
  smacv2_5_units: smax/smacv2_5_units
  smacv2_5_units_fixtypes: smax/smacv2_5_units_fixtypes
  smacv2_5_units_fixpos: smax/smacv2_5_units_fixpos
  smacv2_5_units_fixboth: smax/smacv2_5_units_fixboth
  smacv2_10_units: smax/smacv2_10_units
  smacv2_10_units_fixtypes: smax/smacv2_10_units_fixtypes
  smacv2_10_units_fixpos: smax/smacv2_10_units_fixpos
  smacv2_10_units_fixboth: smax/smacv2_10_units_fixboth
overrides: {}
mode: fused
resources:
  num_cpus: 2
  num_gpus: 1
concurrency: 0
