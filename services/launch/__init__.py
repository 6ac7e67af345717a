"""Starting runs: the train CLI, the fused, local and cluster launchers, the driver of a
distributed run, preflight checks, the services: config, sweeps."""
