# kubectl apply -k deploy/k8s/postgres: replicas that share jobs, events and the queue in
# PostgreSQL (the secret `material-transfer-store`, key `url`: postgres://...) and job files on a
# ReadWriteMany volume, scaled on the queue depth (deploy/README.md).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../embedded
  - hpa.yaml
patches:
  - path: deployment.yaml
  - target:
      kind: PersistentVolumeClaim
      name: material-transfer-data
    patch: |-
      - op: replace
        path: /spec/accessModes
        value: ["ReadWriteMany"]
