base: overcooked_base.yaml
run:
  name: paper
env:
  layout: cramped_room
