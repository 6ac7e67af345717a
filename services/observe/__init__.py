"""Observability: Prometheus metrics, reports and robust statistics of sweeps, run plots."""
