# FOREWARN on NVIDIA GPU nodes (the NVIDIA device plugin or GPU operator installed):
#   kubectl apply -k deploy/k8s/overlays/gpu
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../../base
images:
  - name: forewarn
    newName: forewarn  # where you pushed docker/Dockerfile.cuda's image
    newTag: cuda
patches:
  - path: gpu.yaml
