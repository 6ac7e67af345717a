base: overcooked_v2_base.yaml
run:
  name: paper
env:
  layout: counter_circuit
