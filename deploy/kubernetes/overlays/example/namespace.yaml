# Pod Security Admission "restricted": the pods already meet it (non-root, no privilege
# escalation, all capabilities dropped, RuntimeDefault seccomp), so it is enforced.
apiVersion: v1
kind: Namespace
metadata:
  name: mmrnet
  labels:
    app.kubernetes.io/part-of: mmrnet
    pod-security.kubernetes.io/enforce: restricted
    pod-security.kubernetes.io/enforce-version: latest
