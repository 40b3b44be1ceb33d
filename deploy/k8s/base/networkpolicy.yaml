# Who may reach what. The coordinator's gRPC port admits only pods labelled
# drfsearch.io/coordinator-client=true (the workers and the trainer carry it; give it to client
# pods, e.g. CI jobs running `drfsearch submit`) in this namespace, and clients from
# namespaces labelled the same; its metrics port admits Prometheus (namespace `monitoring`).
# Workers and trainers accept only metric scrapes.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: drfsearch-coordinator
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/name: drfsearch-coordinator
  policyTypes: [Ingress]
  ingress:
    - ports:
        - port: 50051
          protocol: TCP
      from:
        - podSelector:
            matchLabels:
              drfsearch.io/coordinator-client: "true"
        - namespaceSelector:
            matchLabels:
              drfsearch.io/coordinator-client: "true"
    - ports:
        - port: 9100
          protocol: TCP
      from:
        - namespaceSelector:
            matchLabels:
              kubernetes.io/metadata.name: monitoring
---
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: drfsearch-workers
spec:
  podSelector:
    matchExpressions:
      - key: app.kubernetes.io/name
        operator: In
        values: [drfsearch-worker, drfsearch-trainer]
  policyTypes: [Ingress]
  ingress:
    - ports:
        - port: 9101
          protocol: TCP
      from:
        - namespaceSelector:
            matchLabels:
              kubernetes.io/metadata.name: monitoring
