# Scale on CPU: inference is CPU-bound, so CPU utilisation tracks load. onnxruntime's workers
# stop spinning after each run (service/inference/session.py), so idle pods read as idle.
# Alternative, on queue depth (mmrnet_requests_in_flight through the Prometheus adapter):
# ../components/hpa-queue-depth.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: mmrnet
  labels:
    app.kubernetes.io/name: mmrnet
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: mmrnet
  # Two, so that a pod restart or a node drain (pdb.yaml) never leaves nothing to serve.
  minReplicas: 2
  maxReplicas: 10
  metrics:
    # Of the CPU request (2 cores). A pod is saturated near 100 % (both cores busy, about
    # 8.6 requests/s, README "Measured figures"); 70 % adds pods before the queue fills.
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    scaleUp:
      # A new pod takes seconds to load and warm the model: add up to 2 pods a minute.
      stabilizationWindowSeconds: 30
      policies:
        - type: Pods
          value: 2
          periodSeconds: 60
    scaleDown:
      # Bursty camera traffic: wait 5 minutes of low load, then remove one pod a minute.
      stabilizationWindowSeconds: 300
      policies:
        - type: Pods
          value: 1
          periodSeconds: 60
