# Cluster-internal address of the API, /dashboard and /metrics: mmrnet.<namespace>:8000.
# Named `mmrnet` because prometheus-operator takes the `job` label from the Service name, and the
# alert rules (docker/prometheus/alerts.yml) select job="mmrnet".
apiVersion: v1
kind: Service
metadata:
  name: mmrnet
  labels:
    app.kubernetes.io/name: mmrnet
    app.kubernetes.io/component: inference
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: mmrnet
    app.kubernetes.io/component: inference
  ports:
    - name: http # the ServiceMonitor scrapes this port by name
      port: 8000
      targetPort: http
      protocol: TCP
  # The request window (/v1/requests, the dashboard) is per pod. For a client that looks its
  # own request up by id afterwards, pin it to one pod (docs/operations.md, "Kubernetes"):
  # sessionAffinity: ClientIP
