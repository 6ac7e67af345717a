# What `make demo` runs: Dec-ADQN on SMAX 3m in local mode (Ray actors, the gRPC replay
# service, the learner and the evaluator on 127.0.0.1), a few minutes on a 2-core CPU.
# SMAX, not OvercookedV2: on cramped_room a greedy policy this short plays one stalled
# episode in every test env and scores 0 (docs/testing.md, "The demo's zero"); here the
# greedy test starts from random positions and wins.
base: smax_3m.yaml
train:
  total_timesteps: 80000
  test_interval: 20000
  test_episodes: 32
