# Scales on the jobs waiting in the shared queue. Every replica reports that same figure
# (`material_transfer_queue_depth` from GET /metrics counts the queue of all replicas), so it is
# an External metric, one value for the Deployment, with a target per pod: the HPA asks for
# ceil(depth / 2) replicas. (A Pods metric would average N copies of the whole queue and grow to
# maxReplicas.) prometheus-adapter serves it from the scrape (prometheus-adapter-rules.yaml).
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: material-transfer
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: material-transfer
  minReplicas: 1
  maxReplicas: 4
  metrics:
    - type: External
      external:
        metric:
          name: material_transfer_queue_depth
        target:
          type: AverageValue
          averageValue: "2"
  behavior:
    scaleDown:
      # A job runs for minutes: do not remove pods as soon as a queue empties.
      stabilizationWindowSeconds: 600
