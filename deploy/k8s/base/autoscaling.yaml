# Replicas follow the queue: forewarn_queue_depth per pod (its 1-minute average, through the Prometheus
# adapter rule in deploy/k8s/prometheus-adapter/values.yaml), with CPU beside it. The autoscaler takes
# the larger proposal, and when the queue metric cannot be read it still scales up on CPU alone.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: forewarn
spec:
  scaleTargetRef: {apiVersion: apps/v1, kind: Deployment, name: forewarn}
  minReplicas: 2
  maxReplicas: 10
  metrics:
    # about 2 waiting requests: a 2-core replica at ~3.6 decisions/s, ~1.1 s each on the Cup bundle;
    # beyond it latency climbs to saturation (docs/deployment.md, "Capacity")
    - type: Pods
      pods:
        metric: {name: forewarn_queue_depth}
        target: {type: AverageValue, averageValue: "2"}
    - type: Resource
      resource:
        name: cpu
        target: {type: Utilization, averageUtilization: 80}
  behavior:
    scaleUp:  # a replica takes ~10-30 s to load: add up to 2 at once
      stabilizationWindowSeconds: 0
      policies: [{type: Pods, value: 2, periodSeconds: 30}]
    scaleDown:  # robots come in waves; keep replicas 5 minutes after the queue empties
      stabilizationWindowSeconds: 300
      policies: [{type: Pods, value: 1, periodSeconds: 60}]
