base: overcooked_base.yaml
run:
  name: paper
env:
  layout: counter_circuit
