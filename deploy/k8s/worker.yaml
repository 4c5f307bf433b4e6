# The workers: through the Service they reach whichever server owns the store. Each
# renders with as many threads as its CPU limit (rounded up); on SIGTERM it finishes the
# tile in hand, uploads it, hands the rest back and exits, within the grace period.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: tessera-worker
  labels:
    app.kubernetes.io/name: tessera-worker
spec:
  # KEDA owns the count (worker-autoscaling.yaml), from zero.
  replicas: 0
  selector:
    matchLabels:
      app.kubernetes.io/name: tessera-worker
  template:
    metadata:
      labels:
        app.kubernetes.io/name: tessera-worker
    spec:
      # Long enough for the longest tile: the default tiles take seconds.
      terminationGracePeriodSeconds: 300
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
      containers:
        - name: worker
          image: tessera
          command: ["tessera-worker", "--server", "http://tessera:8080", "--cache", "/cache"]
          env:
            - name: RUST_LOG
              value: info
            - name: TESSERA_LOG_FORMAT
              value: json
            - name: TESSERA_WORKER_TOKEN
              valueFrom:
                secretKeyRef: {name: tessera, key: worker-token}
            # Render threads = the CPU limit in whole cores.
            - name: TESSERA_THREADS
              valueFrom:
                resourceFieldRef: {containerName: worker, resource: limits.cpu, divisor: "1"}
            - name: HOSTNAME
              valueFrom:
                fieldRef: {fieldPath: metadata.name}
          resources:
            requests: {cpu: "4", memory: 2Gi}
            limits: {cpu: "4", memory: 8Gi}
          volumeMounts:
            - name: cache
              mountPath: /cache
      volumes:
        # Scene bundles, fetched once per job by hash.
        - name: cache
          emptyDir: {sizeLimit: 20Gi}
---
# Scale-downs and drains take workers a quarter at a time; each hands its tiles back.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: tessera-worker
spec:
  maxUnavailable: 25%
  selector:
    matchLabels:
      app.kubernetes.io/name: tessera-worker
