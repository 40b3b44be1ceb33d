# Grafana data sources for the compose stack, provisioned at start-up.
apiVersion: 1
datasources:
  - name: Prometheus
    uid: drfsearch-prometheus
    type: prometheus
    access: proxy
    url: http://prometheus:9090
    isDefault: true
    jsonData:
      timeInterval: 5s
  # The results database, read-only (the frser-sqlite-datasource plugin, GF_INSTALL_PLUGINS in
  # compose.yaml): the "Batches by status" panel.
  - name: Results DB
    uid: drfsearch-results-db
    type: frser-sqlite-datasource
    access: proxy
    jsonData:
      path: /var/lib/drfsearch/db/results.db
      pathPrefix: "file:"
      pathOptions: "mode=ro"
