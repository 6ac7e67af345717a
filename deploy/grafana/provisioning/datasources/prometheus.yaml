# Grafana datasource provisioning: the Prometheus that scrapes the runs
# (deploy/prometheus/prometheus.yml). The dashboards refer to it by this uid.
apiVersion: 1
datasources:
  - name: decadqn-prometheus
    uid: decadqn-prometheus
    type: prometheus
    access: proxy
    # Where Prometheus listens as seen from Grafana's server; edit for a remote one.
    url: http://127.0.0.1:9090
    isDefault: true
    jsonData:
      timeInterval: 5s        # the scrape interval, so $__rate_interval covers >= 4 scrapes
