# Prometheus scrape config for decadqn runs and the Ray cluster they run on.
#
#   prometheus --config.file=deploy/prometheus/prometheus.yml
#
# Runs announce their /metrics endpoints in /tmp/decadqn/prometheus_sd/ (the default of
# services.metrics.sd_dir and DECADQN_PROM_SD_DIR), wherever they were started: a
# `decadqn train`, every run of a sweep, every role of a local-mode run. Add a glob here
# for runs told to use another directory (e.g. a shared one on a cluster).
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
          - /tmp/decadqn/prometheus_sd/*.json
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
