# Not labelled drfsearch.io/coordinator-client: that label on a namespace admits all of its
# pods to the coordinator (networkpolicy.yaml), meant for other namespaces' clients.
apiVersion: v1
kind: Namespace
metadata:
  name: drfsearch
