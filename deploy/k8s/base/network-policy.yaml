# The replicas take HTTP and nothing else, and reach only the router (their zenoh traffic rides the
# connection they open to it) and DNS; the router's replica port admits only the replicas.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: forewarn
spec:
  podSelector:
    matchLabels: {app.kubernetes.io/name: forewarn, app.kubernetes.io/component: server}
  policyTypes: [Ingress, Egress]
  ingress:
    - ports:  # robots, the load balancer, Prometheus
        - {port: http, protocol: TCP}
  egress:
    - to:
        - podSelector:
            matchLabels: {app.kubernetes.io/name: forewarn, app.kubernetes.io/component: zenoh-router}
      ports:
        - {port: 7448, protocol: TCP}
    - ports:  # DNS, to resolve zenoh-router
        - {port: 53, protocol: UDP}
        - {port: 53, protocol: TCP}
---
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: zenoh-router
spec:
  podSelector:
    matchLabels: {app.kubernetes.io/name: forewarn, app.kubernetes.io/component: zenoh-router}
  policyTypes: [Ingress]
  ingress:
    - ports:  # robots, from wherever the Service is exposed
        - {port: 7447, protocol: TCP}
    - from:
        - podSelector:
            matchLabels: {app.kubernetes.io/name: forewarn, app.kubernetes.io/component: server}
      ports:
        - {port: 7448, protocol: TCP}
