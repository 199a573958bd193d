# FOREWARN on CPU nodes: kubectl apply -k deploy/k8s/overlays/cpu
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../../base
images:
  - name: forewarn
    newName: forewarn  # where you pushed docker/Dockerfile's image, e.g. registry.example/forewarn
    newTag: cpu
patches:
  - path: resources.yaml
