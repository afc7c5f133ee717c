# Scale on queue depth instead of CPU: the average of mmrnet_requests_in_flight per pod (the
# service's in-flight gauge: requests being served or waiting for a model slot), served to the
# HPA by the Prometheus adapter (prometheus-adapter-rules.yaml: its rules config). Reacts to a
# backlog directly, whatever the CPU figure; needs the adapter installed and the ServiceMonitor
# scraping (the `namespace` and `pod` labels come from it). Add to an overlay:
#   components:
#     - ../../components/hpa-queue-depth
apiVersion: kustomize.config.k8s.io/v1alpha1
kind: Component
patches:
  - path: hpa-patch.yaml
