base: smax_base.yaml
run:
  name: paper
env:
  map: 3s5z_vs_3s6z
