# kubectl apply -k deploy/k8s  (deploy/README.md: what to set first)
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
  - hpa.yaml
images:
  - name: material-transfer
    newName: material-transfer
    newTag: latest
