# Its own identity, with no token mounted (deployment.yaml): the service calls no API.
apiVersion: v1
kind: ServiceAccount
metadata:
  name: mmrnet
  labels:
    app.kubernetes.io/name: mmrnet
automountServiceAccountToken: false
