# An example installation: namespace `drfsearch`, the image from a registry, bigger workers,
# a storage class for the database, Prometheus in namespace `monitoring`. Copy this folder
# and change what differs in your cluster, then:
#   kubectl kustomize deploy/k8s/overlays/example | kubectl apply -f -
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization

namespace: drfsearch

resources:
  - namespace.yaml
  - ../../base

images:
  - name: drfsearch
    newName: registry.example.com/drfsearch
    newTag: 0.1.0

# Settings that differ from the base (merged into the generated ConfigMaps).
configMapGenerator:
  - name: drfsearch-worker
    behavior: merge
    literals:
      - DRFSEARCH_WORKER_CAPACITY=4
  - name: drfsearch-coordinator
    behavior: merge
    literals:
      - DRFSEARCH_LEASE_S=60

patches:
  # Four shards at once need four CPUs (requests = limits = capacity).
  - target:
      kind: Deployment
      name: drfsearch-worker
    patch: |-
      - op: replace
        path: /spec/template/spec/containers/0/resources
        value:
          requests: {cpu: "4", memory: 2Gi}
          limits: {cpu: "4", memory: 4Gi}
  # The database on a local-SSD storage class.
  - target:
      kind: StatefulSet
      name: drfsearch-coordinator
    patch: |-
      - op: add
        path: /spec/volumeClaimTemplates/0/spec/storageClassName
        value: local-ssd
  # This installation's Prometheus and namespace; capacity 4 + prefetch 1 outstanding shards
  # per replica; at most 10 workers.
  - target:
      kind: ScaledObject
      name: drfsearch-worker
    patch: |-
      - op: replace
        path: /spec/maxReplicaCount
        value: 10
      - op: replace
        path: /spec/triggers/0/metadata
        value:
          serverAddress: http://prometheus-operated.monitoring.svc:9090
          query: >-
            max(drfsearch_queue_depth_shards{namespace="drfsearch"})
            + (sum(drfsearch_worker_active_shards{namespace="drfsearch"}) or vector(0))
          threshold: "5"
          activationThreshold: "0"
          ignoreNullValues: "true"
