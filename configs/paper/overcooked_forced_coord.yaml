base: overcooked_base.yaml
run:
  name: paper
env:
  layout: forced_coord
