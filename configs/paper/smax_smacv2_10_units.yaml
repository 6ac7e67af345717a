base: smax_base.yaml
run:
  name: paper
env:
  map: smacv2_10_units
