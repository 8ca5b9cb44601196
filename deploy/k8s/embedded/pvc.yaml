# Job inputs, outputs and checkpoints (--data-dir) of the one pod; the postgres/ overlay asks for
# ReadWriteMany so that its replicas share the job files.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: material-transfer-data
spec:
  accessModes: ["ReadWriteOnce"]
  resources:
    requests:
      storage: 20Gi
