# Alerts on the service's own metrics (service/metrics.py); thresholds are starting points.
groups:
  - name: forewarn
    rules:
      - alert: ForewarnReplicaNotReady
        expr: forewarn_ready == 0
        for: 5m
        labels: {severity: warning}
        annotations:
          summary: "replica {{ $labels.instance }} is not ready (bundle loading, failed or draining)"
      - alert: ForewarnSteerSlow
        expr: histogram_quantile(0.95, sum by (le) (rate(forewarn_stage_seconds_bucket{stage="total"}[5m]))) > 5
        for: 10m
        labels: {severity: warning}
        annotations:
          summary: "p95 of model requests is {{ $value | humanizeDuration }}"
      - alert: ForewarnQueueBacklog
        expr: max_over_time(forewarn_queue_depth[5m]) > 32
        for: 5m
        labels: {severity: warning}
        annotations:
          summary: "replica {{ $labels.instance }} has {{ $value }} requests waiting"
      - alert: ForewarnRejecting
        expr: sum by (reason) (rate(forewarn_rejected_total[5m])) > 0.1
        for: 5m
        labels: {severity: critical}
        annotations:
          summary: "requests refused: {{ $labels.reason }} at {{ $value }}/s"
      - alert: ForewarnServerErrors
        expr: sum(rate(forewarn_requests_total{status=~"5.."}[5m])) / sum(rate(forewarn_requests_total[5m])) > 0.05
        for: 5m
        labels: {severity: critical}
        annotations:
          summary: "{{ $value | humanizePercentage }} of requests end in a 5xx"
