# Prometheus for the compose stack (deploy/compose.yaml): every drfsearch process serves
# /metrics (metric names: deploy/README.md). The coordinator on 9100, workers and the trainer
# on 9101; `role` tells the dashboard which is which.
global:
  scrape_interval: 5s
  evaluation_interval: 15s

scrape_configs:
  - job_name: coordinator
    static_configs:
      - targets: ["coordinator:9100"]
        labels:
          role: coordinator
  - job_name: worker
    static_configs:
      - targets: ["worker-1:9101", "worker-2:9101"]
        labels:
          role: search-worker
  - job_name: trainer
    static_configs:
      - targets: ["trainer:9101"]
        labels:
          role: trainer
  - job_name: prometheus
    static_configs:
      - targets: ["localhost:9090"]
