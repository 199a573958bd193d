# One GPU per replica on a GPU node; the models run in bf16 on CUDA (the image sets FOREWARN_DEVICE=cuda).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: forewarn
spec:
  template:
    spec:
      nodeSelector:
        nvidia.com/gpu.present: "true"  # the label NVIDIA's GPU feature discovery puts on GPU nodes
      tolerations:  # GPU node pools are often tainted so that only GPU pods land there
        - {key: nvidia.com/gpu, operator: Exists, effect: NoSchedule}
      containers:
        - name: forewarn
          resources:
            requests: {cpu: "2", memory: 4Gi, nvidia.com/gpu: 1}
            limits: {cpu: "2", memory: 8Gi, nvidia.com/gpu: 1}
