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
            # The store URL holds the database password: a file from the secret
            # material-transfer-store (key `url`), not an environment value.
            - name: MT_STORE_FILE
              value: /run/secrets/material-transfer-store/url
            # The store's replica name: a restarted pod takes its own jobs back.
            - name: MT_REPLICA_ID
              valueFrom:
                fieldRef:
                  fieldPath: metadata.name
          volumeMounts:
            - name: store
              mountPath: /run/secrets/material-transfer-store
              readOnly: true
      volumes:
        - name: store
          secret:
            secretName: material-transfer-store
            defaultMode: 0440
