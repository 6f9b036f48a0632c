# The router is stateless: every Envoy replica has the same per-replica routes from the same
# config, so any of them sends a given x-sqdm-session-id (rN-...) to the same learner, sqdm-learner-N.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: sqdm-learner-envoy
  labels:
    app.kubernetes.io/name: sqdm-learner
    app.kubernetes.io/component: router
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: sqdm-learner
      app.kubernetes.io/component: router
  template:
    metadata:
      labels:
        app.kubernetes.io/name: sqdm-learner
        app.kubernetes.io/component: router
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9902"
        prometheus.io/path: /stats/prometheus
    spec:
      automountServiceAccountToken: false
      # Longer than the learner's drain: a Scan stream through this Envoy may still be finishing.
      terminationGracePeriodSeconds: 40
      securityContext:
        runAsNonRoot: true
        # The distroless Envoy image's nonroot user.
        runAsUser: 65532
        runAsGroup: 65532
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: envoy
          image: envoyproxy/envoy:distroless-v1.39.1
          imagePullPolicy: IfNotPresent
          command: ["/usr/local/bin/envoy"]
          args:
            - --config-path
            - /etc/envoy/envoy.yaml
            - --log-level
            - info
            # Hot restart needs shared memory; Kubernetes replaces pods instead.
            - --disable-hot-restart
            - --drain-time-s
            - "25"
          ports:
            - name: grpc
              containerPort: 50051
              protocol: TCP
            - name: admin
              containerPort: 9902
              protocol: TCP
          readinessProbe:
            httpGet:
              path: /ready
              port: admin
            periodSeconds: 5
          livenessProbe:
            httpGet:
              path: /ready
              port: admin
            initialDelaySeconds: 5
            periodSeconds: 10
            failureThreshold: 3
          resources:
            requests:
              cpu: 100m
              memory: 64Mi
            limits:
              cpu: "1"
              memory: 256Mi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            privileged: false
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: config
              mountPath: /etc/envoy
              readOnly: true
      volumes:
        - name: config
          configMap:
            name: sqdm-learner-envoy
