# Voluntary disruptions (node drains, upgrades) take search workers one at a time, each
# draining its shards; with zero replicas there is nothing to protect. The coordinator has
# no PodDisruptionBudget: a budget on a single replica would block node drains forever, and
# its restart loses nothing (the database is the state; leases outlive it).
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: drfsearch-worker
  labels:
    app.kubernetes.io/name: drfsearch-worker
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: drfsearch-worker
---
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: drfsearch-trainer
  labels:
    app.kubernetes.io/name: drfsearch-trainer
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: drfsearch-trainer
