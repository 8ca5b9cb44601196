# Replicas on the PostgreSQL store: each pod claims queued jobs under a lease, so pods may come
# and go one at a time; a pod that stops hands its running jobs back at their checkpoints.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: material-transfer
spec:
  replicas: 2
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxSurge: 1
      maxUnavailable: 0
  template:
    spec:
      containers:
        - name: material-transfer
          env:
            - name: MT_STORE
              valueFrom:
                secretKeyRef:
                  name: material-transfer-store
                  key: url
            # The store's replica name: a restarted pod takes its own jobs back.
            - name: MT_REPLICA_ID
              valueFrom:
                fieldRef:
                  fieldPath: metadata.name
