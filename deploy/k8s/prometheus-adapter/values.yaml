# Helm values for the prometheus-community/prometheus-adapter chart: it serves forewarn_queue_depth per
# pod on the custom metrics API, which the HorizontalPodAutoscaler (base/autoscaling.yaml) reads.
#   helm install prometheus-adapter prometheus-community/prometheus-adapter -n monitoring \
#     -f deploy/k8s/prometheus-adapter/values.yaml
# If you run an adapter already, add the rule below to its rules instead.
prometheus:
  url: http://prometheus-operated.monitoring.svc  # your Prometheus
  port: 9090
rules:
  default: false
  custom:
    - seriesQuery: 'forewarn_queue_depth{namespace=~".+",pod=~".+"}'
      resources:  # the ServiceMonitor's target labels name the pod and its namespace
        overrides:
          namespace: {resource: namespace}
          pod: {resource: pod}
      name:
        matches: ^forewarn_queue_depth$
        as: forewarn_queue_depth
      # a gauge sampled at scrape time: average a minute of it, so one burst does not add a replica
      metricsQuery: 'sum by (<<.GroupBy>>) (avg_over_time(<<.Series>>{<<.LabelMatchers>>}[1m]))'
