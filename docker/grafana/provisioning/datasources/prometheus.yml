# Grafana datasource provisioning (mounted at /etc/grafana/provisioning/datasources).
# The uid is fixed: the dashboard JSON refers to it, so the dashboard works on a fresh Grafana.
apiVersion: 1

deleteDatasources:
  - name: Prometheus
    orgId: 1

datasources:
  - name: Prometheus
    uid: mmrnet-prometheus
    type: prometheus
    access: proxy
    orgId: 1
    url: http://prometheus:9090
    isDefault: true
    editable: false
    jsonData:
      timeInterval: 15s
      httpMethod: POST
