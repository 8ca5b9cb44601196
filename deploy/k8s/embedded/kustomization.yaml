# kubectl apply -k deploy/k8s/embedded  (one pod, the embedded store; deploy/k8s/postgres: replicas on
# PostgreSQL with an autoscaler; deploy/README.md: what to set first)
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
labels:
  - pairs:
      app.kubernetes.io/name: material-transfer
    includeSelectors: true
resources:
  - deployment.yaml
  - service.yaml
  - pdb.yaml
  - pvc.yaml
images:
  - name: material-transfer
    newName: material-transfer
    newTag: 0.1.0
