"""Exact tabular theory of Dec-ADQN on finite Dec-POMDPs (pure numpy).

dpomdp_parser / matrix_game  read problems into a `model.DecPOMDP`
policy                       deterministic policies as tables over action-observation histories
evaluation                   exact J(π) and centralized U^π by dynamic programming over histories
projection                   exact Q_i^π = E[U^π | τ_i, u_i] and exact best responses
dapi                         Theorem 1's policy iteration, restarts and the person-by-person certificate
sampling                     Proposition 1: least squares on sampled Bellman targets
cli                          `decadqn tabular`
"""
