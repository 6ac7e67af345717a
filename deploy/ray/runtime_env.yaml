# Ray runtime environment for submitting decadqn jobs from the repository root:
#
#   ray job submit --address http://HEAD:8265 --runtime-env deploy/ray/runtime_env.yaml -- \
#     decadqn sweep configs/sweeps/ci.yaml --out /shared/sweeps/ci
#
# The working directory (the repository, ~2 MB) is uploaded to the cluster and unpacked on
# every node; the nodes must already have the project's dependencies (the image in
# deploy/kuberay/, or `pip install -c constraints.txt -e .` on each node).
working_dir: .
excludes:
  - .venv
  - runs
  - .git
  - "**/__pycache__"
  - .pytest_cache
  - "*.egg-info"
env_vars:
  # Each run's Python output reaches the job log as it happens.
  PYTHONUNBUFFERED: "1"
  # `ray job stop` sends the driver SIGTERM and SIGKILLs it this many seconds later (Ray's
  # default is 3): the driver's stop checkpoints the learner and the whole replay buffer
  # first (docs/distributed.md, Stopping). A second `ray job stop` does not cut it short.
  RAY_JOB_STOP_WAIT_TIME_S: "600"
