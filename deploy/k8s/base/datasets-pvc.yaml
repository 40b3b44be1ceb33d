# Lyft-format datasets, read-only for the coordinator (it resolves by-reference scenes at the
# path it sees: /data/...) and the trainer (its --train-data). Clients that cannot name a
# path here submit with `drfsearch submit --inline` instead.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: drfsearch-datasets
  labels:
    app.kubernetes.io/name: drfsearch-datasets
spec:
  accessModes: [ReadOnlyMany]
  resources:
    requests:
      storage: 20Gi
