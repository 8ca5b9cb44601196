# Job inputs, outputs and checkpoints (--data-dir). ReadWriteMany so that replicas can share it;
# a single replica works with ReadWriteOnce.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: material-transfer-data
spec:
  accessModes: ["ReadWriteMany"]
  resources:
    requests:
      storage: 20Gi
