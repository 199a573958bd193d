# Prometheus Operator: scrape every replica's /metrics on the Service's `http` port (no API key needed).
# The target labels it adds (namespace, pod) are what the adapter rule maps to pods. A Prometheus from
# kube-prometheus-stack selects ServiceMonitors by its release label: add `release: <name>` here.
apiVersion: monitoring.coreos.com/v1
kind: ServiceMonitor
metadata:
  name: forewarn
  labels: {app.kubernetes.io/name: forewarn}
spec:
  selector:
    matchLabels: {app.kubernetes.io/name: forewarn, app.kubernetes.io/component: server}
  endpoints:
    - port: http
      path: /metrics
      interval: 15s
