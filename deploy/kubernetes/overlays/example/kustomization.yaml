# An example installation: namespace `mmrnet`, the image from a registry, labels that
# kube-prometheus-stack (helm release `kube-prometheus-stack`) selects on. Copy this overlay
# per installation and change what is marked.
#
#   kubectl apply -k deploy/kubernetes/overlays/example
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: mmrnet
resources:
  - namespace.yaml
  - ../../base
# Optional pieces (docs/operations.md, "Kubernetes"):
# components:
#   - ../../components/model-volume     # serve a model from a read-only volume
#   - ../../components/hpa-queue-depth  # scale on queue depth instead of CPU
images:
  # Built from docker/Dockerfile and pushed: `docker build -f docker/Dockerfile -t
  # registry.example.com/robotics/mmrnet:0.1.0 . && docker push ...`. Pin a tag (or a digest).
  - name: mmrnet
    newName: registry.example.com/robotics/mmrnet # CHANGE: your registry
    newTag: 0.1.0
patches:
  # Prometheus (kube-prometheus-stack) loads ServiceMonitors and PrometheusRules carrying its
  # release label. CHANGE: your release name, or whatever its *Selector fields ask for.
  - target:
      group: monitoring.coreos.com
      version: v1
    patch: |-
      - op: add
        path: /metadata/labels/release
        value: kube-prometheus-stack
  # Replica range for this site: CHANGE to its peak request rate (docs: ~8.6 requests/s per
  # replica with the default threads).
  - target:
      kind: HorizontalPodAutoscaler
      name: mmrnet
    patch: |-
      - op: replace
        path: /spec/minReplicas
        value: 2
      - op: replace
        path: /spec/maxReplicas
        value: 6
