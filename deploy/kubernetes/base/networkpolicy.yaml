# Ingress to the HTTP port only (clients, the ingress controller, Prometheus); no egress at all:
# the service calls nothing and resolves no names (not even DNS). Kubelet probes come from the
# node, which the common CNIs (Calico, Cilium) always let through. Narrow `from` in an overlay
# to the namespaces of the robot cells and of Prometheus if the cluster is shared.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: mmrnet
  labels:
    app.kubernetes.io/name: mmrnet
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/name: mmrnet
      app.kubernetes.io/component: inference
  policyTypes:
    - Ingress
    - Egress
  ingress:
    - ports:
        - port: 8000
          protocol: TCP
  egress: [] # none
