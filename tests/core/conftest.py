import os

# Tests run on CPU; keep XLA from grabbing every core's thread pool at once.
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")
