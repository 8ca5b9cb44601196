# Scales on the jobs waiting per pod: `material_transfer_queue_depth` from GET /metrics, served
# to the custom metrics API by prometheus-adapter (prometheus-adapter-rules.yaml). More than one
# replica needs the PostgreSQL store and a shared data volume (deploy/README.md).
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
    - type: Pods
      pods:
        metric:
          name: material_transfer_queue_depth
        target:
          type: AverageValue
          averageValue: "2"
  behavior:
    scaleDown:
      # A job runs for minutes: do not remove pods as soon as a queue empties.
      stabilizationWindowSeconds: 600
