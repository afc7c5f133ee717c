# MMRNet on Kubernetes: the base every overlay starts from (deploy with an overlay, e.g.
# `kubectl apply -k deploy/kubernetes/overlays/example`). docs/operations.md, "Kubernetes".
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
labels:
  # On every object's metadata, not the selectors (these must stay stable across releases).
  - pairs:
      app.kubernetes.io/part-of: mmrnet
    includeSelectors: false
resources:
  - serviceaccount.yaml
  - deployment.yaml
  - service.yaml
  - hpa.yaml
  - pdb.yaml
  - networkpolicy.yaml
  # prometheus-operator CRDs: the cluster needs them installed (kube-prometheus-stack does).
  - servicemonitor.yaml
  - prometheusrule.yaml # generated: deploy/kubernetes/render_rules.py
