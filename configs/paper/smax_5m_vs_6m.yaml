base: smax_base.yaml
run:
  name: paper
env:
  map: 5m_vs_6m
