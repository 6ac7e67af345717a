base: smax_base.yaml
run:
  name: paper
env:
  map: 10m_vs_11m
