# The servers: two replicas on one PostgreSQL store. The owner of the store answers
# /api/v1/health with 200 and is Ready; the standby answers 503 (not Ready, so the
# Service sends it nothing) and 200 with ?live (alive: liveness does not restart it).
# When the owner dies its database session and lock go, and the standby takes over
# within a second.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: tessera-server
  labels:
    app.kubernetes.io/name: tessera-server
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: tessera-server
  template:
    metadata:
      labels:
        app.kubernetes.io/name: tessera-server
      annotations:
        # For a Prometheus that scrapes annotated pods (the autoscaler reads
        # tessera_tiles{state="queued"}); /metrics takes the admin token.
        prometheus.io/scrape: "true"
        prometheus.io/port: "8080"
        prometheus.io/path: /metrics
    spec:
      # SIGTERM: the server stops taking requests, finishes its writes and exits 0.
      terminationGracePeriodSeconds: 60
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        fsGroup: 10001
      containers:
        - name: server
          image: tessera
          command: ["tessera-server", "--listen", "0.0.0.0:8080", "--data", "/data", "--workers", "0"]
          ports:
            - name: http
              containerPort: 8080
          env:
            - name: RUST_LOG
              value: info
            - name: TESSERA_LOG_FORMAT
              value: json
            - name: TESSERA_STORE
              valueFrom:
                secretKeyRef: {name: tessera, key: store-url}
            - name: TESSERA_TOKEN
              valueFrom:
                secretKeyRef: {name: tessera, key: client-token}
            - name: TESSERA_ADMIN_TOKEN
              valueFrom:
                secretKeyRef: {name: tessera, key: admin-token}
            - name: TESSERA_WORKER_TOKEN
              valueFrom:
                secretKeyRef: {name: tessera, key: worker-token}
          readinessProbe:
            httpGet: {path: /api/v1/health, port: http}
            periodSeconds: 2
            failureThreshold: 1
          livenessProbe:
            httpGet: {path: "/api/v1/health?live", port: http}
            periodSeconds: 10
            failureThreshold: 3
          resources:
            requests: {cpu: "1", memory: 1Gi}
            limits: {memory: 4Gi}
          volumeMounts:
            - name: data
              mountPath: /data
      volumes:
        - name: data
          persistentVolumeClaim:
            claimName: tessera-data
---
apiVersion: v1
kind: Service
metadata:
  name: tessera
  labels:
    app.kubernetes.io/name: tessera-server
spec:
  selector:
    app.kubernetes.io/name: tessera-server
  ports:
    - name: http
      port: 8080
      targetPort: http
---
# Voluntary disruptions (node drains, upgrades) leave one server running.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: tessera-server
spec:
  minAvailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: tessera-server
