# 2 cores per replica, as measured (docs/deployment.md, "Capacity"); the service sizes its torch threads
# to the CPU limit. Memory: the Cup bundle with its bf16 LM, batches of 16 requests of 100 plans.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: forewarn
spec:
  template:
    spec:
      containers:
        - name: forewarn
          resources:
            requests: {cpu: "2", memory: 2Gi}
            limits: {cpu: "2", memory: 4Gi}
