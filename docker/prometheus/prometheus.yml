# Prometheus configuration for the docker-compose stack (docker-compose.yml at the repo root).
# Mounted read-only at /etc/prometheus/prometheus.yml; the rules next to it at
# /etc/prometheus/alerts.yml. Check both with:
#   promtool check config docker/prometheus/prometheus.yml
global:
  scrape_interval: 15s
  scrape_timeout: 10s
  evaluation_interval: 15s
  external_labels:
    stack: mmrnet

rule_files:
  - alerts.yml

# No Alertmanager ships with the stack: firing alerts are shown on Prometheus's /alerts page and
# in Grafana. To route them to a pager, add an Alertmanager service and uncomment:
# alerting:
#   alertmanagers:
#     - static_configs:
#         - targets: ["alertmanager:9093"]

scrape_configs:
  # The MMRNet inference service (GET /metrics). The alert rules select job="mmrnet".
  - job_name: mmrnet
    metrics_path: /metrics
    static_configs:
      - targets: ["mmrnet:8000"]

  - job_name: prometheus
    static_configs:
      - targets: ["localhost:9090"]
