# Search workers: stateless apart from caches, any number, added and removed at any time. The
# replica count belongs to the KEDA ScaledObject (scaledobject.yaml); leave `replicas` unset so
# applying this file again does not fight it.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: drfsearch-worker
  labels:
    app.kubernetes.io/name: drfsearch-worker
    app.kubernetes.io/component: search-worker
spec:
  revisionHistoryLimit: 3
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxUnavailable: 0
      maxSurge: 25%
  selector:
    matchLabels:
      app.kubernetes.io/name: drfsearch-worker
  template:
    metadata:
      labels:
        app.kubernetes.io/name: drfsearch-worker
        app.kubernetes.io/component: search-worker
        # Admitted to the coordinator by networkpolicy.yaml.
        drfsearch.io/coordinator-client: "true"
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9101"
        prometheus.io/path: /metrics
    spec:
      # Longer than DRFSEARCH_DRAIN_TIMEOUT_S (30 s, config/worker.env): on SIGTERM queued
      # leases go back at once, running shards get the drain timeout to finish and report,
      # and what is left is handed back as retryable before the kubelet's SIGKILL.
      terminationGracePeriodSeconds: 60
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: worker
          image: drfsearch
          args: [worker]
          env:
            - name: DRFSEARCH_WORKER_NAME
              valueFrom:
                fieldRef:
                  fieldPath: metadata.name
          envFrom:
            - configMapRef:
                name: drfsearch-worker
            # Required: the tokens (see deploy/README.md, "Secrets and TLS"). Without them
            # the pod does not start, and the coordinator refuses to serve without tokens.
            - secretRef:
                name: drfsearch-secrets
          ports:
            - name: metrics
              containerPort: 9101
          # A worker serves no gRPC; its Prometheus endpoint answers while the process runs.
          # (Its connection to the coordinator shows as drfsearch_workers_live there.)
          livenessProbe:
            httpGet:
              path: /metrics
              port: metrics
            periodSeconds: 15
            timeoutSeconds: 5
            failureThreshold: 4
          # One CPU per shard unrolled at once: requests = limits = DRFSEARCH_WORKER_CAPACITY
          # (Guaranteed QoS, so unrolls are not throttled below what the capacity promises).
          resources:
            requests:
              cpu: "2"
              memory: 1Gi
            limits:
              cpu: "2"
              memory: 2Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: [ALL]
          volumeMounts:
            # ca.crt: the CA the coordinator's certificate is checked against.
            - name: tls
              mountPath: /etc/drfsearch/tls
              readOnly: true
            - name: cache
              mountPath: /var/cache/drfsearch
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: tls
          secret:
            secretName: drfsearch-tls
            items:
              - key: ca.crt
                path: ca.crt
        - name: cache
          emptyDir:
            sizeLimit: 2Gi
        - name: tmp
          emptyDir: {}
