base: smax_base.yaml
run:
  name: paper
env:
  map: 3s5z
