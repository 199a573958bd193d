# The zenoh router: robots and replicas are its clients, so a robot's query reaches every replica
# wherever its pod runs. One router: two behind one Service without a link between them would split
# the robots from the replicas, hence also `Recreate`.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: zenoh-router
  labels: {app.kubernetes.io/name: forewarn, app.kubernetes.io/component: zenoh-router}
spec:
  replicas: 1
  strategy: {type: Recreate}
  selector:
    matchLabels: {app.kubernetes.io/name: forewarn, app.kubernetes.io/component: zenoh-router}
  template:
    metadata:
      labels: {app.kubernetes.io/name: forewarn, app.kubernetes.io/component: zenoh-router}
    spec:
      enableServiceLinks: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 65534
        seccompProfile: {type: RuntimeDefault}
      containers:
        - name: zenohd
          image: eclipse/zenoh:1.10.2  # the version of the eclipse-zenoh package the service uses
          args: ["-c", "/etc/zenoh/router.json5"]
          ports:
            - {name: robots, containerPort: 7447, protocol: TCP}
            - {name: replicas, containerPort: 7448, protocol: TCP}
          readinessProbe:
            tcpSocket: {port: replicas}
            periodSeconds: 5
          livenessProbe:
            tcpSocket: {port: replicas}
            periodSeconds: 10
            failureThreshold: 3
          resources:
            requests: {cpu: 100m, memory: 64Mi}
            limits: {cpu: "1", memory: 256Mi}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: {drop: [ALL]}
          volumeMounts:
            - {name: config, mountPath: /etc/zenoh, readOnly: true}
      volumes:
        - name: config
          configMap: {name: zenoh-router}
---
# ClusterIP: robots outside the cluster need 7447 exposed (a LoadBalancer Service of their own, with TLS);
# 7448 stays inside the cluster
apiVersion: v1
kind: Service
metadata:
  name: zenoh-router
  labels: {app.kubernetes.io/name: forewarn, app.kubernetes.io/component: zenoh-router}
spec:
  selector: {app.kubernetes.io/name: forewarn, app.kubernetes.io/component: zenoh-router}
  ports:
    - {name: robots, port: 7447, targetPort: robots, protocol: TCP}
    - {name: replicas, port: 7448, targetPort: replicas, protocol: TCP}
