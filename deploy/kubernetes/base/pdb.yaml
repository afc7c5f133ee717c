# Voluntary disruptions (node drains, cluster upgrades) take down at most one pod at a time.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: mmrnet
  labels:
    app.kubernetes.io/name: mmrnet
spec:
  # maxUnavailable rather than minAvailable: it stays right whatever replica count the HPA picks.
  maxUnavailable: 1
  # A pod that is not ready (e.g. its model failed to load) serves nothing: evicting it must not
  # block a drain.
  unhealthyPodEvictionPolicy: AlwaysAllow
  selector:
    matchLabels:
      app.kubernetes.io/name: mmrnet
      app.kubernetes.io/component: inference
