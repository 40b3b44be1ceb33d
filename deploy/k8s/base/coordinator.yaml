# The coordinator: exactly one replica (SQLite has one writer, and exactly one process must
# create and migrate the file), its database on a PersistentVolumeClaim on a local-disk
# storage class (WAL mode does not work over network file systems). A restart resumes every
# batch from the database.
apiVersion: v1
kind: Service
metadata:
  name: drfsearch-coordinator
  labels:
    app.kubernetes.io/name: drfsearch-coordinator
    app.kubernetes.io/component: coordinator
spec:
  selector:
    app.kubernetes.io/name: drfsearch-coordinator
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      appProtocol: grpc
    - name: metrics
      port: 9100
      targetPort: metrics
---
# The StatefulSet's governing Service (stable pod DNS name).
apiVersion: v1
kind: Service
metadata:
  name: drfsearch-coordinator-headless
  labels:
    app.kubernetes.io/name: drfsearch-coordinator
    app.kubernetes.io/component: coordinator
spec:
  clusterIP: None
  publishNotReadyAddresses: true
  selector:
    app.kubernetes.io/name: drfsearch-coordinator
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: drfsearch-coordinator
  labels:
    app.kubernetes.io/name: drfsearch-coordinator
    app.kubernetes.io/component: coordinator
spec:
  replicas: 1
  serviceName: drfsearch-coordinator-headless
  podManagementPolicy: OrderedReady
  updateStrategy:
    type: RollingUpdate
  selector:
    matchLabels:
      app.kubernetes.io/name: drfsearch-coordinator
  template:
    metadata:
      labels:
        app.kubernetes.io/name: drfsearch-coordinator
        app.kubernetes.io/component: coordinator
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9100"
        prometheus.io/path: /metrics
    spec:
      # SIGTERM: stop accepting calls, let in-flight ones finish, stop the reaper and the
      # checkpointer. Workers' leases outlive a restart (--lease-s).
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: coordinator
          image: drfsearch
          args: [coordinator]
          envFrom:
            - configMapRef:
                name: drfsearch-coordinator
            # Required: the tokens (see deploy/README.md, "Secrets and TLS"). Without them
            # the pod does not start, and the coordinator refuses to serve without tokens.
            - secretRef:
                name: drfsearch-secrets
          ports:
            - name: grpc
              containerPort: 50051
            - name: metrics
              containerPort: 9100
            - name: health
              containerPort: 50052
          # Native gRPC probes (grpc.health.v1, Kubernetes >= 1.27): the same check as
          # `drfsearch health`, on the plaintext health-only port (the probes speak no TLS). Start-up allows for migrating a large database.
          startupProbe:
            grpc:
              port: 50052
            periodSeconds: 5
            failureThreshold: 60
          readinessProbe:
            grpc:
              port: 50052
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 2
          livenessProbe:
            grpc:
              port: 50052
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 6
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
            - name: tls
              mountPath: /etc/drfsearch/tls
              readOnly: true
            - name: db
              mountPath: /var/lib/drfsearch/db
            - name: datasets
              mountPath: /data
              readOnly: true
            - name: tmp
              mountPath: /tmp
      volumes:
        # The server's certificate and key (a cert-manager Certificate or
        # `kubectl create secret tls drfsearch-tls`): the coordinator serves TLS only.
        - name: tls
          secret:
            secretName: drfsearch-tls
        - name: datasets
          persistentVolumeClaim:
            claimName: drfsearch-datasets
            readOnly: true
        - name: tmp
          emptyDir: {}
  volumeClaimTemplates:
    - metadata:
        name: db
      spec:
        accessModes: [ReadWriteOnce]
        resources:
          requests:
            storage: 20Gi
