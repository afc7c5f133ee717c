# Prometheus adapter (kubernetes-sigs/prometheus-adapter) rule for the queue-depth HPA: the
# `rules` section of its config (helm chart prometheus-community/prometheus-adapter: under
# `rules.custom` in its values). Not a Kubernetes object: the kustomization does not apply it.
# Check with: kubectl get --raw \
#   "/apis/custom.metrics.k8s.io/v1beta1/namespaces/mmrnet/pods/*/mmrnet_requests_in_flight"
rules:
  custom:
    - seriesQuery: 'mmrnet_requests_in_flight{namespace!="",pod!=""}'
      resources:
        overrides:
          namespace: {resource: namespace}
          pod: {resource: pod}
      name:
        matches: "^mmrnet_requests_in_flight$"
        as: "mmrnet_requests_in_flight"
      # Averaged over a minute: the gauge is sampled every 15 s and jumps with each burst.
      metricsQuery: 'avg_over_time(<<.Series>>{<<.LabelMatchers>>}[1m])'
