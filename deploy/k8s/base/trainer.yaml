# The trainer: leases training rounds, builds DRF-augmented demonstrations, fine-tunes the
# parent policy and publishes the child. One replica is enough for one round at a time; more
# replicas train rounds of different parents side by side.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: drfsearch-trainer
  labels:
    app.kubernetes.io/name: drfsearch-trainer
    app.kubernetes.io/component: trainer
spec:
  replicas: 1
  revisionHistoryLimit: 3
  # A round is leased to one process: replace the trainer rather than run two during a
  # rollout (the old one hands its round back on SIGTERM).
  strategy:
    type: Recreate
  selector:
    matchLabels:
      app.kubernetes.io/name: drfsearch-trainer
  template:
    metadata:
      labels:
        app.kubernetes.io/name: drfsearch-trainer
        app.kubernetes.io/component: trainer
        drfsearch.io/coordinator-client: "true"
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9101"
        prometheus.io/path: /metrics
    spec:
      # SIGTERM stops fine-tuning between iterations and hands the round back.
      terminationGracePeriodSeconds: 60
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: trainer
          image: drfsearch
          args: [trainer]
          env:
            - name: DRFSEARCH_TRAINER_NAME
              valueFrom:
                fieldRef:
                  fieldPath: metadata.name
            # candle's CPU threads: the container's CPUs.
            - name: RAYON_NUM_THREADS
              value: "4"
          envFrom:
            - configMapRef:
                name: drfsearch-trainer
            # Required: the tokens (see deploy/README.md, "Secrets and TLS"). Without them
            # the pod does not start, and the coordinator refuses to serve without tokens.
            - secretRef:
                name: drfsearch-secrets
          ports:
            - name: metrics
              containerPort: 9101
          livenessProbe:
            httpGet:
              path: /metrics
              port: metrics
            periodSeconds: 15
            timeoutSeconds: 5
            failureThreshold: 4
          resources:
            requests:
              cpu: "4"
              memory: 4Gi
            limits:
              cpu: "4"
              memory: 8Gi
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
            - name: work
              mountPath: /var/lib/drfsearch/trainer
            - name: datasets
              mountPath: /data
              readOnly: true
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: tls
          secret:
            secretName: drfsearch-tls
            items:
              - key: ca.crt
                path: ca.crt
        - name: work
          emptyDir:
            sizeLimit: 10Gi
        - name: datasets
          persistentVolumeClaim:
            claimName: drfsearch-datasets
            readOnly: true
        - name: tmp
          emptyDir: {}
