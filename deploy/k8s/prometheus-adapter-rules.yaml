# prometheus-adapter configuration (its `rules:` section, e.g. the Helm chart's `rules.custom`)
# that serves the server's queue depth to the custom metrics API for hpa.yaml. Not part of the
# kustomization: it belongs to the adapter's own deployment.
rules:
  - seriesQuery: 'material_transfer_queue_depth{namespace!="",pod!=""}'
    resources:
      overrides:
        namespace: {resource: namespace}
        pod: {resource: pod}
    name:
      as: material_transfer_queue_depth
    metricsQuery: 'max(<<.Series>>{<<.LabelMatchers>>}) by (<<.GroupBy>>)'
