base: smax_base.yaml
run:
  name: paper
env:
  map: 6h_vs_8z
