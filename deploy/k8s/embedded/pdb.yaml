# Voluntary evictions (node drains) take one pod at a time; its running jobs resume elsewhere
# or at its restart from their checkpoints.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: material-transfer
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/component: server
