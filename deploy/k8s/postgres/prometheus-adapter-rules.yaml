# prometheus-adapter configuration (its `externalRules:` section, e.g. the Helm chart's
# `rules.external`) that serves the shared queue's depth to the external metrics API for hpa.yaml.
# Every replica reports the whole queue, so the rule takes their max, not their sum. Not part of
# the kustomization: it belongs to the adapter's own deployment.
externalRules:
  - seriesQuery: 'material_transfer_queue_depth{namespace!=""}'
    resources:
      overrides:
        namespace: {resource: namespace}
    name:
      as: material_transfer_queue_depth
    metricsQuery: 'max(<<.Series>>{<<.LabelMatchers>>})'
