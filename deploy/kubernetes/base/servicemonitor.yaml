# prometheus-operator: scrape GET /metrics of each pod behind the Service (per pod: the metrics
# are per replica; Grafana and the alert rules aggregate them).
# The job label is the Service name, `mmrnet`, which the alert rules select on. Prometheus
# picks this up only if the labels match its serviceMonitorSelector (kube-prometheus-stack:
# release=<helm release>); the overlay adds that label.
apiVersion: monitoring.coreos.com/v1
kind: ServiceMonitor
metadata:
  name: mmrnet
  labels:
    app.kubernetes.io/name: mmrnet
spec:
  selector:
    matchLabels:
      app.kubernetes.io/name: mmrnet
      app.kubernetes.io/component: inference
  endpoints:
    - port: http
      path: /metrics
      # The compose stack's figures (docker/prometheus/prometheus.yml).
      interval: 15s
      scrapeTimeout: 10s
      # With the API key set (deployment.yaml, MMRNET_API_KEY), /metrics needs it:
      # authorization:
      #   type: Bearer
      #   credentials:
      #     name: mmrnet-api-key
      #     key: api-key
