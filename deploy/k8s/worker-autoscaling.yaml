# KEDA scales the workers from zero on the tiles waiting in the queue, as the servers'
# /metrics report them to Prometheus (tessera_tiles{state="queued"}): one worker for
# every 8 queued tiles, up to 100; back to zero 5 minutes after the queue empties.
# Needs KEDA (keda.sh) and a Prometheus scraping the servers; see DEPLOY.md.
apiVersion: keda.sh/v1alpha1
kind: ScaledObject
metadata:
  name: tessera-worker
spec:
  scaleTargetRef:
    name: tessera-worker
  minReplicaCount: 0
  maxReplicaCount: 100
  pollingInterval: 15
  cooldownPeriod: 300
  triggers:
    - type: prometheus
      metadata:
        serverAddress: http://prometheus-server.monitoring.svc:80
        # The owner's figure (a standby exports none); leased tiles keep their workers.
        query: sum(tessera_tiles{state=~"queued|leased"})
        threshold: "8"
        activationThreshold: "0"
