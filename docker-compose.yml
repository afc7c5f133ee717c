# MMRNet stack: the inference service, Prometheus with the alert rules, Grafana provisioned.
#
#   docker compose up -d --build     # then see docs/operations.md
#
# Ports (host side; change the left-hand number to move one):
#   8000  mmrnet      HTTP API, /dashboard (reliability dashboard), /metrics
#   9090  prometheus  Prometheus UI and API (/alerts shows firing alerts); loopback only
#   3000  grafana     Grafana (login GRAFANA_ADMIN_USER / GRAFANA_ADMIN_PASSWORD, default
#                     admin / admin); loopback only
# Volumes:
#   prometheus-data   Prometheus TSDB (15 days retention)
#   grafana-data      Grafana's sqlite database (users, preferences); dashboards and the
#                     datasource are provisioned read-only from ./docker/grafana
#   ./models          optional: mount your own model directory (see MMRNET_MODEL_PATH below)
name: mmrnet

services:
  mmrnet:
    build:
      context: .
      dockerfile: docker/Dockerfile
    image: mmrnet:latest
    restart: unless-stopped
    environment:
      # The default model is baked into the image at this path. To serve another model,
      # mount it (e.g. "./models:/models:ro" under volumes) and point this at it.
      MMRNET_MODEL_PATH: /opt/mmrnet/models/mmrnet_default.onnx
      MMRNET_INTRA_OP_THREADS: ${MMRNET_INTRA_OP_THREADS:-2}
      MMRNET_REQUEST_WINDOW: ${MMRNET_REQUEST_WINDOW:-100}
      MMRNET_LOG_LEVEL: ${MMRNET_LOG_LEVEL:-info}
    ports:
      - "${MMRNET_PORT:-8000}:8000"
    # The image's HEALTHCHECK polls GET /readyz; Prometheus waits for it.
    stop_grace_period: 30s

  prometheus:
    image: prom/prometheus:v2.54.1
    restart: unless-stopped
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.path=/prometheus
      - --storage.tsdb.retention.time=15d
      - --web.enable-lifecycle
    volumes:
      - ./docker/prometheus/prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - ./docker/prometheus/alerts.yml:/etc/prometheus/alerts.yml:ro
      - prometheus-data:/prometheus
    ports:
      - "127.0.0.1:9090:9090"
    depends_on:
      mmrnet:
        condition: service_healthy

  grafana:
    image: grafana/grafana-oss:11.2.2
    restart: unless-stopped
    environment:
      GF_SECURITY_ADMIN_USER: ${GRAFANA_ADMIN_USER:-admin}
      GF_SECURITY_ADMIN_PASSWORD: ${GRAFANA_ADMIN_PASSWORD:-admin}
      GF_USERS_ALLOW_SIGN_UP: "false"
      GF_ANALYTICS_REPORTING_ENABLED: "false"
      GF_ANALYTICS_CHECK_FOR_UPDATES: "false"
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /etc/grafana/dashboards/mmrnet.json
    volumes:
      - ./docker/grafana/provisioning:/etc/grafana/provisioning:ro
      - ./docker/grafana/dashboards:/etc/grafana/dashboards:ro
      - grafana-data:/var/lib/grafana
    ports:
      - "127.0.0.1:3000:3000"
    depends_on:
      - prometheus

volumes:
  prometheus-data:
  grafana-data:
