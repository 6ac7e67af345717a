"""decadqn core: pure-JAX environments adapters, networks, losses, the update step, acting,
the fused trainer and the exact tabular theory. Imports no Ray, gRPC or Prometheus."""
