# Prometheus of docker/compose.yaml: scrapes every replica of the `forewarn` service (compose's DNS
# answers the service name with one A record per replica) and evaluates the alert rules.
global:
  scrape_interval: 5s
  evaluation_interval: 15s

rule_files:
  - /etc/prometheus/alerts.yml

scrape_configs:
  - job_name: forewarn
    metrics_path: /metrics
    dns_sd_configs:
      - names: [forewarn]
        type: A
        port: 8000
        refresh_interval: 15s
