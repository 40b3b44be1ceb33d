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
