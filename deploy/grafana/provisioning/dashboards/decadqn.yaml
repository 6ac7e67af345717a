# Grafana dashboard provisioning: loads deploy/grafana/dashboards/*.json. Mount or copy that
# folder to the path below (see docs/observability.md).
apiVersion: 1
providers:
  - name: decadqn
    folder: decadqn
    type: file
    disableDeletion: false
    allowUiUpdates: true
    updateIntervalSeconds: 30
    options:
      path: /var/lib/grafana/dashboards/decadqn
      foldersFromFilesStructure: false
