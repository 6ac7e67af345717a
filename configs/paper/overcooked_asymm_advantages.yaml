base: overcooked_base.yaml
run:
  name: paper
env:
  layout: asymm_advantages
