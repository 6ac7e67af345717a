"""The distributed system around decadqn_core: replay, actors, learner, evaluator, launchers."""
