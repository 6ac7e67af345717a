# Overcooked v1 (paper Appendix C, fully observable), Table 1's Overcooked hyperparameters.
base: overcooked_v2_base.yaml
env:
  name: overcooked
