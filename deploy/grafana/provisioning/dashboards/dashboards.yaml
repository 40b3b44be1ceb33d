# Loads every dashboard JSON kept in deploy/grafana/dashboards/ (mounted read-only).
apiVersion: 1
providers:
  - name: drfsearch
    folder: drfsearch
    type: file
    disableDeletion: true
    allowUiUpdates: false
    updateIntervalSeconds: 30
    options:
      path: /var/lib/grafana/dashboards
      foldersFromFilesStructure: false
