# drfsearch on Kubernetes: one coordinator (StatefulSet, SQLite on a PersistentVolumeClaim),
# search workers (Deployment, scaled by KEDA on the coordinator's queue depth, to zero when
# idle), a trainer (Deployment). Render: `kubectl kustomize deploy/k8s/overlays/example`.
# Step by step and the reasons: deploy/README.md.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization

labels:
  - pairs:
      app.kubernetes.io/part-of: drfsearch
    includeSelectors: false

resources:
  - coordinator.yaml
  - worker.yaml
  - trainer.yaml
  - datasets-pvc.yaml
  - scaledobject.yaml
  - pdb.yaml
  - networkpolicy.yaml

# Settings as environment variables (every flag has one: `drfsearch <command> --help`). The
# generated names carry a hash of the contents, so a changed setting rolls the pods.
configMapGenerator:
  - name: drfsearch-coordinator
    envs: [config/coordinator.env]
  - name: drfsearch-worker
    envs: [config/worker.env]
  - name: drfsearch-trainer
    envs: [config/trainer.env]

images:
  - name: drfsearch
    newName: drfsearch
    newTag: local
