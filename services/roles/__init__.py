"""The roles of a distributed run (actor, learner, evaluator, the replay host) and the Ray
actor shells that run them."""
