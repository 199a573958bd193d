# FOREWARN on Kubernetes, the parts both overlays share. Apply an overlay, not this directory:
#   kubectl apply -k deploy/k8s/overlays/cpu     (or overlays/gpu)
# docs/deployment.md, "4. Kubernetes", explains each object.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - forewarn.yaml
  - zenoh-router.yaml
  - network-policy.yaml
  - autoscaling.yaml
  - monitoring.yaml
configMapGenerator:
  # the names get a hash of the contents, so a changed setting or router config rolls the pods
  - name: forewarn-settings
    envs: [settings.env]
  - name: zenoh-router
    files: [router.json5=zenoh-router.json5]
  # docker/grafana/dashboards/forewarn.json (kustomize reads no file outside this directory; a test
  # keeps the copy identical), for Grafana's dashboard sidecar, which finds it by its label
  - name: forewarn-grafana-dashboard
    files: [grafana/forewarn.json]
    options:
      disableNameSuffixHash: true
      labels: {grafana_dashboard: "1"}
