base: overcooked_base.yaml
run:
  name: paper
env:
  layout: coord_ring
