# Prometheus scrape config for decadqn runs and the Ray cluster they run on.
#
#   prometheus --config.file=deploy/prometheus/prometheus.yml
#
# Relative paths are resolved against this file's directory, so the discovery glob below is
# <repo>/runs/prometheus_sd/*.json: the default services.metrics.sd_dir of runs started from
# the repository root (run.run_dir: runs). Point it elsewhere, or add globs, when runs use
# another run_dir or DECADQN_PROM_SD_DIR.
global:
  scrape_interval: 5s       # a smoke run lasts a minute; paper runs hours
  scrape_timeout: 4s
  evaluation_interval: 15s

scrape_configs:
  # Every process of every run (fused trainer, driver, learner, actors, evaluator, replay)
  # writes one target file when its /metrics is up and removes it when it stops.
  - job_name: decadqn
    # The run processes label their own series with run/algorithm/environment/seed; keep
    # those. Processes that don't (the replay server) get them from the target file.
    honor_labels: true
    file_sd_configs:
      - files:
          - ../../runs/prometheus_sd/*.json
        refresh_interval: 5s

  # Ray's own metrics (nodes, tasks, actors, object store, GPUs). Ray's head writes this
  # discovery file with every node's --metrics-export-port; with `ray start --temp-dir`
  # it lives in that directory instead of /tmp/ray.
  - job_name: ray
    file_sd_configs:
      - files:
          - /tmp/ray/prom_metrics_service_discovery.json
        refresh_interval: 15s

  - job_name: prometheus
    static_configs:
      - targets: ["127.0.0.1:9090"]
