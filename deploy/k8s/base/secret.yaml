# Secrets every drfsearch container reads as environment variables (envFrom, optional), e.g.
# bearer tokens once the coordinator checks them. Empty here: fill it from your secret store
# (an overlay's secretGenerator, sealed-secrets, external-secrets), never in git.
apiVersion: v1
kind: Secret
metadata:
  name: drfsearch-secrets
type: Opaque
stringData: {}
