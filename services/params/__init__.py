"""The parameter service: the learner publishes versioned per-agent parameters, actors and
evaluators pull the newest ones over gRPC."""
