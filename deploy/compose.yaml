# drfsearch on one host with its dashboards: a coordinator (SQLite on a named volume), two
# search workers, a trainer, Prometheus scraping every process, Grafana with its data source
# and the drfsearch dashboard provisioned, and Datasette serving the results database
# read-only with canned queries for the documented views. Step by step: deploy/README.md.
#
#   export DRFSEARCH_WORKER_TOKEN=$(openssl rand -hex 32) DRFSEARCH_CLIENT_TOKEN=$(openssl rand -hex 32)
#   docker compose -f deploy/compose.yaml up -d --build
#   DRFSEARCH_TOKEN=$DRFSEARCH_CLIENT_TOKEN drfsearch submit --coordinator http://127.0.0.1:50051 \
#       --data /data/lyft-sample/single_scene.zarr --start 10,60 --agents 6 --wait
#
# The two tokens are required (compose refuses to start without them): the coordinator listens
# on the containers' network and serves nobody without a token. gRPC stays plaintext here, on a
# host port bound to 127.0.0.1; beyond one host use TLS (deploy/README.md, Kubernetes).
#
# Host ports are bound to 127.0.0.1 only: gRPC 50051, Prometheus 9090, Grafana 3000,
# Datasette 8001. Datasets are mounted read-only at /data (DRFSEARCH_DATA_DIR, default the
# `shared/data` folder beside the checkout); paths in a batch are the ones the coordinator
# sees, so by-reference batches name /data/...; `submit --inline` needs no shared path.

x-drfsearch: &drfsearch
  image: ${DRFSEARCH_IMAGE:-drfsearch:local}
  # Every drfsearch service names the build, so `up --build` never tries to pull the local tag
  # (the second and later builds are the first one's cached layers).
  build:
    context: ..
    dockerfile: deploy/Dockerfile
  restart: unless-stopped
  environment: &env
    DRFSEARCH_LOG: ${DRFSEARCH_LOG:-info}
    # The default dataset of every command run inside a container.
    DRFSEARCH_LYFT_SAMPLE: /data/lyft-sample/single_scene.zarr
    # Workers and the trainer present the worker token; the coordinator takes both tokens.
    DRFSEARCH_TOKEN: ${DRFSEARCH_WORKER_TOKEN:?set DRFSEARCH_WORKER_TOKEN (openssl rand -hex 32)}
    DRFSEARCH_WORKER_TOKENS: ${DRFSEARCH_WORKER_TOKEN:?set DRFSEARCH_WORKER_TOKEN}
    DRFSEARCH_CLIENT_TOKENS: ${DRFSEARCH_CLIENT_TOKEN:?set DRFSEARCH_CLIENT_TOKEN (openssl rand -hex 32)}
  volumes:
    - ${DRFSEARCH_DATA_DIR:-../../shared/data}:/data:ro

x-worker: &worker
  <<: *drfsearch
  command:
    - worker
    - --coordinator=http://coordinator:50051
    - --metrics-listen=0.0.0.0:9101
    - --policy-cache=/tmp/policy-cache
  # Workers serve no gRPC: the image's health check is the coordinator's.
  healthcheck:
    disable: true
  depends_on:
    coordinator:
      condition: service_healthy
  # Longer than the worker's --drain-timeout-s (30 s): SIGTERM drains, then hands back.
  stop_grace_period: 45s

services:
  coordinator:
    <<: *drfsearch
    command:
      - coordinator
      - --listen=0.0.0.0:50051
      - --db=/var/lib/drfsearch/db/results.db
      - --metrics-listen=0.0.0.0:9100
      # Dataset references resolve only under this folder (the read-only mount below).
      - --dataset-root=/data
    volumes:
      - results:/var/lib/drfsearch/db
      - ${DRFSEARCH_DATA_DIR:-../../shared/data}:/data:ro
    ports:
      - "127.0.0.1:50051:50051"
    # The image's HEALTHCHECK: `drfsearch health` against 127.0.0.1:50051.
    stop_grace_period: 20s

  worker-1:
    <<: *worker
    environment:
      <<: *env
      DRFSEARCH_WORKER_NAME: worker-1
      DRFSEARCH_WORKER_CAPACITY: ${DRFSEARCH_WORKER_CAPACITY:-1}

  worker-2:
    <<: *worker
    environment:
      <<: *env
      DRFSEARCH_WORKER_NAME: worker-2
      DRFSEARCH_WORKER_CAPACITY: ${DRFSEARCH_WORKER_CAPACITY:-1}

  trainer:
    <<: *drfsearch
    command:
      - trainer
      - --coordinator=http://coordinator:50051
      - --metrics-listen=0.0.0.0:9101
      - --work-dir=/var/lib/drfsearch/trainer
      - --train-data=/data/lyft-sample/single_scene.zarr
    healthcheck:
      disable: true
    depends_on:
      coordinator:
        condition: service_healthy
    volumes:
      - trainer:/var/lib/drfsearch/trainer
      - ${DRFSEARCH_DATA_DIR:-../../shared/data}:/data:ro
    # SIGTERM stops fine-tuning between iterations and hands the round back.
    stop_grace_period: 30s

  prometheus:
    image: ${PROMETHEUS_IMAGE:-prom/prometheus:v2.53.0}
    restart: unless-stopped
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.path=/prometheus
      - --storage.tsdb.retention.time=15d
    volumes:
      - ./prometheus/prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - prometheus:/prometheus
    ports:
      - "127.0.0.1:9090:9090"
    depends_on:
      - coordinator

  grafana:
    image: ${GRAFANA_IMAGE:-grafana/grafana:11.1.0}
    restart: unless-stopped
    environment:
      GF_AUTH_ANONYMOUS_ENABLED: "true"
      GF_AUTH_ANONYMOUS_ORG_ROLE: Viewer
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /var/lib/grafana/dashboards/drfsearch.json
    # Every panel reads Prometheus (batches by status too: the coordinator's
    # drfsearch_batches{status} gauge), so Grafana needs no plugin and no database mount.
    volumes:
      - ./grafana/provisioning:/etc/grafana/provisioning:ro
      - ./grafana/dashboards:/var/lib/grafana/dashboards:ro
    ports:
      - "127.0.0.1:3000:3000"
    depends_on:
      - prometheus

  datasette:
    image: ${DATASETTE_IMAGE:-datasetteproject/datasette:0.65.1}
    restart: unless-stopped
    # No write plugin and no --root: the server only reads. The database file is opened
    # mutable (not --immutable/-i) so Datasette sees the coordinator's commits as they land.
    command:
      - datasette
      - serve
      - /var/lib/drfsearch/db/results.db
      - --host=0.0.0.0
      - --port=8001
      - --metadata=/etc/datasette/metadata.yaml
      - --setting
      - sql_time_limit_ms
      - "5000"
    volumes:
      - ./datasette/metadata.yaml:/etc/datasette/metadata.yaml:ro
      - results:/var/lib/drfsearch/db:ro
    ports:
      - "127.0.0.1:8001:8001"
    depends_on:
      coordinator:
        condition: service_healthy

volumes:
  results:
  trainer:
  prometheus:
