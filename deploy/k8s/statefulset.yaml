# The learners. A StatefulSet rather than a Deployment: each replica keeps its own session store on
# its own volume and has a stable DNS name (sqdm-learner-N.sqdm-learner-headless). Replica N stamps
# its session ids `rN-...` (SQDM_REPLICA_ID) and the Envoy router (envoy.yaml) sends each
# session's calls to the replica its id names.
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: sqdm-learner
  labels:
    app.kubernetes.io/name: sqdm-learner
    app.kubernetes.io/component: learner
spec:
  serviceName: sqdm-learner-headless
  # Must match the endpoints, per-replica clusters and routes of envoy.yaml (validate-deploy.sh).
  replicas: 3
  # Replicas are independent (no quorum): start and replace them in parallel.
  podManagementPolicy: Parallel
  updateStrategy:
    type: RollingUpdate
  selector:
    matchLabels:
      app.kubernetes.io/name: sqdm-learner
      app.kubernetes.io/component: learner
  template:
    metadata:
      labels:
        app.kubernetes.io/name: sqdm-learner
        app.kubernetes.io/component: learner
      annotations:
        # Plain Prometheus pod discovery (deploy/prometheus/prometheus.yml); no operator needed.
        prometheus.io/scrape: "true"
        prometheus.io/port: "8080"
        prometheus.io/path: /metrics
    spec:
      serviceAccountName: sqdm-learner
      automountServiceAccountToken: false
      # Above SQDM_UNREADY_GRACE_SECONDS + SQDM_DRAIN_SECONDS (learner.env), so the drain ends
      # before the SIGKILL.
      terminationGracePeriodSeconds: 35
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        fsGroupChangePolicy: OnRootMismatch
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: learner
          image: sqdm-learner
          imagePullPolicy: IfNotPresent
          args: ["serve"]
          env:
            - name: SQDM_GRPC_ADDR
              value: 0.0.0.0:50051
            - name: SQDM_HTTP_ADDR
              value: 0.0.0.0:8080
            - name: SQDM_DATA_DIR
              value: /var/lib/sqdm-learner
            # The pod's ordinal (label set by the StatefulSet controller, Kubernetes >= 1.28), so
            # sqdm-learner-N stamps its sessions `rN-...`. It stays with the pod's name and volume
            # across restarts, and so do the sessions' routes.
            - name: SQDM_POD_INDEX
              valueFrom:
                fieldRef:
                  fieldPath: metadata.labels['apps.kubernetes.io/pod-index']
            - name: SQDM_REPLICA_ID
              value: r$(SQDM_POD_INDEX)
          envFrom:
            - configMapRef:
                name: sqdm-learner-config
          ports:
            - name: grpc
              containerPort: 50051
              protocol: TCP
            - name: http
              containerPort: 8080
              protocol: TCP
          # Liveness: the standard grpc.health.v1 service (empty service name = the server).
          livenessProbe:
            grpc:
              port: 50051
            initialDelaySeconds: 5
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          # Readiness: /readyz turns 503 while draining, which takes the pod out of the headless
          # Service's DNS answer before its streams are cut.
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 1
          startupProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 2
            failureThreshold: 30
          resources:
            # A FITC fit on 5 lines x 128 pixels with 1/3 inducing inputs is a few hundred MB at
            # most; the CPU request matches SQDM_FIT_THREADS.
            requests:
              cpu: "2"
              memory: 512Mi
            limits:
              cpu: "2"
              memory: 2Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            privileged: false
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: data
              mountPath: /var/lib/sqdm-learner
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: tmp
          emptyDir:
            sizeLimit: 64Mi
  volumeClaimTemplates:
    - metadata:
        name: data
        labels:
          app.kubernetes.io/name: sqdm-learner
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            storage: 1Gi
