# Search workers scaled on outstanding shards by KEDA (https://keda.sh, an operator to install
# once per cluster) with its Prometheus scaler. KEDA rather than an HPA on an external metric
# through prometheus-adapter: an HPA cannot go below one replica (scale to zero is an alpha
# feature gate), while KEDA deactivates the Deployment itself when the query reads zero and
# activates it on the first queued shard; and the PromQL sits here, beside the Deployment,
# instead of in the adapter's cluster-wide rules. Targets and timings: deploy/README.md,
# "Autoscaling on queue depth".
apiVersion: keda.sh/v1alpha1
kind: ScaledObject
metadata:
  name: drfsearch-worker
  labels:
    app.kubernetes.io/name: drfsearch-worker
    app.kubernetes.io/component: search-worker
spec:
  scaleTargetRef:
    name: drfsearch-worker
  minReplicaCount: 0
  maxReplicaCount: 20
  pollingInterval: 15
  # Seconds after the query last read above zero before the last replica goes: longer than a
  # lease (DRFSEARCH_LEASE_S, 60 s), so shards handed back by expired leases are picked up.
  cooldownPeriod: 300
  advanced:
    horizontalPodAutoscalerConfig:
      behavior:
        scaleUp:
          stabilizationWindowSeconds: 0
          policies:
            - type: Percent
              value: 100
              periodSeconds: 30
        scaleDown:
          # Scale down slowly: a removed worker drains (up to 30 s) and its queued leases go
          # back to the queue.
          stabilizationWindowSeconds: 180
          policies:
            - type: Pods
              value: 2
              periodSeconds: 60
  triggers:
    - type: prometheus
      metadata:
        serverAddress: http://prometheus.monitoring.svc:9090
        # Outstanding work: shards waiting for a lease (the coordinator's gauge) plus the
        # leases workers hold (running, reporting or prefetched), so busy workers are not
        # removed the moment the queue empties. `or vector(0)`: no workers, no series.
        # (An overlay narrows both to its namespace when several installations share one
        # Prometheus: overlays/example.)
        query: >-
          max(drfsearch_queue_depth_shards)
          + (sum(drfsearch_worker_active_shards) or vector(0))
        # Outstanding shards per replica: capacity + prefetch (2 + 1, config/worker.env)
        # keeps every replica's slots full with no idle replica; raise it to trade latency
        # for fewer pods (deploy/README.md).
        threshold: "3"
        # Activate (0 -> 1) as soon as one shard is outstanding.
        activationThreshold: "0"
        # Read zero, not an error, while Prometheus has no sample yet.
        ignoreNullValues: "true"
