# Serve a model from a read-only volume instead of the one baked into the image: swap models
# without rebuilding the image. Add to an overlay:
#   components:
#     - ../../components/model-volume
# The PersistentVolumeClaim `mmrnet-models` must exist in the namespace and hold the model
# with the files the service reads beside it (its card <name>.json; docs/api.md). Every
# replica mounts it, on whichever node: use ReadOnlyMany (or ReadWriteMany) storage. Point
# MMRNET_MODEL_PATH (patch below) at the file.
# A missing or unreadable model keeps the pods not ready (/readyz 503); the rollout stops with
# the old pods still serving.
apiVersion: kustomize.config.k8s.io/v1alpha1
kind: Component
patches:
  - path: deployment-patch.yaml
