# The service replicas: a Deployment that the HorizontalPodAutoscaler (autoscaling.yaml) sizes, the HTTP
# Service in front of them, and a disruption budget. The overlays set the image tag and the resources.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: forewarn
  labels: {app.kubernetes.io/name: forewarn, app.kubernetes.io/component: server}
spec:
  # no `replicas`: the autoscaler owns the count, and every `kubectl apply` would reset it
  selector:
    matchLabels: {app.kubernetes.io/name: forewarn, app.kubernetes.io/component: server}
  strategy:
    rollingUpdate: {maxSurge: 1, maxUnavailable: 0}  # a new replica is ready before an old one stops
  template:
    metadata:
      labels: {app.kubernetes.io/name: forewarn, app.kubernetes.io/component: server}
    spec:
      # preStop (5 s) + FOREWARN_DRAIN_TIMEOUT_S (60 s, the longest deadline) + 10 s to exit
      terminationGracePeriodSeconds: 75
      # Service links would set FOREWARN_PORT=tcp://<ip>:8000 (from the Service `forewarn`) and break
      # the FOREWARN_PORT setting; the replicas find the router by DNS instead
      enableServiceLinks: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001  # the image's user `forewarn`
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile: {type: RuntimeDefault}
      topologySpreadConstraints:  # replicas on different nodes where there are nodes to spare
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels: {app.kubernetes.io/name: forewarn, app.kubernetes.io/component: server}
      containers:
        - name: forewarn
          image: forewarn  # the overlays: forewarn:cpu (docker/Dockerfile), forewarn:cuda (docker/Dockerfile.cuda)
          ports:
            - {name: http, containerPort: 8000, protocol: TCP}  # the API, the probes and /metrics
          envFrom:
            - configMapRef: {name: forewarn-settings}
          env:
            - name: FOREWARN_SERVER_ID  # the pod name: this replica's id in zenoh keys and /info
              valueFrom: {fieldRef: {fieldPath: metadata.name}}
            - name: FOREWARN_API_KEY  # create it first: docs/deployment.md, "4. Kubernetes"
              valueFrom: {secretKeyRef: {name: forewarn-api-key, key: api-key}}
            - name: FOREWARN_EPISODE_KEY  # the same on every replica, so that any one continues an episode
              valueFrom: {secretKeyRef: {name: forewarn-episode-key, key: episode-key}}
          # loading and warming up the bundle: up to 60 x 5 s before the other probes begin (the Cup
          # bundle took 9 s on 2 cores; the image's HEALTHCHECK allows 180 s)
          startupProbe:
            httpGet: {path: /readyz, port: http}
            periodSeconds: 5
            failureThreshold: 60
          readinessProbe:  # 503 while loading or draining: out of the Service until ready
            httpGet: {path: /readyz, port: http}
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 2
          livenessProbe:  # the process answers; a busy engine does not fail it
            httpGet: {path: /healthz, port: http}
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 3
          lifecycle:
            preStop:  # let the Service drop this pod before the process refuses new requests
              sleep: {seconds: 5}
          securityContext:
            allowPrivilegeEscalation: false
            capabilities: {drop: [ALL]}
            # the root filesystem stays writable: the LM backbone cache in /var/cache/forewarn takes a
            # lock file even when the image already holds the converted backbone
---
apiVersion: v1
kind: Service
metadata:
  name: forewarn
  labels: {app.kubernetes.io/name: forewarn, app.kubernetes.io/component: server}
spec:
  selector: {app.kubernetes.io/name: forewarn, app.kubernetes.io/component: server}
  ports:
    - {name: http, port: 8000, targetPort: http, protocol: TCP}
---
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: forewarn
spec:
  maxUnavailable: 1  # node drains take replicas one at a time
  selector:
    matchLabels: {app.kubernetes.io/name: forewarn, app.kubernetes.io/component: server}
