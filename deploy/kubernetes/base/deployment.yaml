# The MMRNet inference service: one uvicorn worker per pod, scaled with replicas (the HPA).
# Image: docker/Dockerfile (non-root UID 10001, port 8000, model baked in at /opt/mmrnet/models).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: mmrnet
  labels:
    app.kubernetes.io/name: mmrnet
    app.kubernetes.io/component: inference
spec:
  # No `replicas`: the HorizontalPodAutoscaler owns the count (hpa.yaml); a value here would
  # reset it on every `kubectl apply`.
  revisionHistoryLimit: 5
  selector:
    matchLabels:
      app.kubernetes.io/name: mmrnet
      app.kubernetes.io/component: inference
  strategy:
    type: RollingUpdate
    rollingUpdate:
      # Bring a new pod up (and ready: model loaded and warmed) before taking an old one down,
      # so a rollout never lowers capacity. A new image whose model fails to load never gets
      # ready, and the rollout stops there with the old pods still serving.
      maxSurge: 1
      maxUnavailable: 0
  template:
    metadata:
      labels:
        app.kubernetes.io/name: mmrnet
        app.kubernetes.io/component: inference
    spec:
      serviceAccountName: mmrnet
      # The service never calls the Kubernetes API.
      automountServiceAccountToken: false
      # preStop sleep (5 s) + MMRNET_SHUTDOWN_GRACE_S (20 s) + 5 s margin: uvicorn gets its
      # whole grace to drain in-flight requests (each has a 10 s MMRNET_REQUEST_TIMEOUT_S
      # deadline) before the kubelet's SIGKILL.
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001 # the image's user (docker/Dockerfile ARG UID)
        runAsGroup: 10001
        fsGroup: 10001 # a mounted model volume is readable by the group
        seccompProfile:
          type: RuntimeDefault
      # Spread replicas over nodes so that one node going down (or being drained within the
      # PodDisruptionBudget) leaves the others serving.
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: mmrnet
              app.kubernetes.io/component: inference
      containers:
        - name: mmrnet
          image: mmrnet # set by the overlay's `images:` (registry and tag)
          imagePullPolicy: IfNotPresent
          # The image's CMD, `mmrnet serve`; every setting comes from the MMRNET_* variables.
          ports:
            - name: http
              containerPort: 8000
              protocol: TCP
          env:
            # Settings are service/settings.py fields (env prefix MMRNET_); tests check the names.
            - name: MMRNET_HOST
              value: "0.0.0.0"
            - name: MMRNET_PORT
              value: "8000"
            # The default model, baked into the image. To serve a model from a volume instead,
            # add the component ../components/model-volume (docs/operations.md, "Kubernetes").
            - name: MMRNET_MODEL_PATH
              value: /opt/mmrnet/models/mmrnet_default.onnx
            # One worker: scale with replicas (the request window and metrics are per process).
            - name: MMRNET_WORKERS
              value: "1"
            # Threads per core: MAX_CONCURRENCY x INTRA_OP_THREADS = the CPU request (2 cores),
            # so model calls never oversubscribe the pod's cores. Latency first (the default):
            # 1 x 2. Throughput first: MAX_CONCURRENCY=2, INTRA_OP_THREADS=1 (README: 8.6 vs
            # 10.4 requests/s on 2 cores).
            - name: MMRNET_MAX_CONCURRENCY
              value: "1"
            - name: MMRNET_INTRA_OP_THREADS
              value: "2"
            - name: MMRNET_INTER_OP_THREADS
              value: "1"
            # RGB and depth are decoded side by side already; OpenCV's own pool only contends.
            - name: MMRNET_OPENCV_THREADS
              value: "1"
            # Requests waiting for a model slot; beyond it the pod answers 503 + Retry-After.
            - name: MMRNET_MAX_QUEUE
              value: "8"
            - name: MMRNET_SHUTDOWN_GRACE_S
              value: "20"
            - name: MMRNET_REQUEST_WINDOW
              value: "100"
            - name: MMRNET_LOG_LEVEL
              value: info
            # Optional API key: create the Secret `mmrnet-api-key` (key `api-key`) to require it
            # on every endpoint but /healthz and /readyz. Then /metrics needs it too: add the
            # `authorization` block shown in servicemonitor.yaml.
            - name: MMRNET_API_KEY
              valueFrom:
                secretKeyRef:
                  name: mmrnet-api-key
                  key: api-key
                  optional: true
          # Measured footprint (VmRSS / VmHWM of `mmrnet serve`, bundled model, commit c9e2fc1,
          # 2-core host; how: docs/operations.md, "Kubernetes"): 270-282 MiB once loaded and
          # warmed; 328 MiB after 20 sample-scene requests (240x320); 357 MiB steady (260
          # requests at 480x640 from 4 clients, request window full); 408 MiB with
          # MAX_CONCURRENCY=2 x 1 thread; 399 MiB after 24 uploads at 1440x1920. 768Mi is about
          # 1.9x the largest: room for bigger uploads and a full window of them.
          # Requests = limits: Guaranteed QoS, and with the kubelet's static CPU manager policy
          # the two cores are the pod's alone (a CPU-hungry neighbour is the first cause of
          # MMRNetLatencyP95High).
          resources:
            requests:
              cpu: "2"
              memory: 768Mi
            limits:
              cpu: "2"
              memory: 768Mi
          # Nothing answers, not even /healthz, until the lifespan has loaded and warmed the
          # model (measured 2.2-2.5 s on the 2-core host; a cold or throttled node is slower).
          # The startup probe allows 2 minutes before the liveness probe takes over.
          startupProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 2
            timeoutSeconds: 2
            failureThreshold: 60
          # Restart only a process that stopped answering. A model that failed to load keeps
          # /healthz at 200 and /readyz at 503 for good (by design): not ready, not restarted.
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 3
          # Route traffic only to a pod whose model is loaded and warmed.
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 2
          lifecycle:
            # Keep serving while the endpoint removal reaches the load balancers, then SIGTERM.
            preStop:
              exec:
                command: ["sleep", "5"]
          securityContext:
            runAsNonRoot: true
            runAsUser: 10001
            runAsGroup: 10001
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
            seccompProfile:
              type: RuntimeDefault
          volumeMounts:
            # The only writes: uploads over 1 MiB per file are spooled to a temporary file
            # while the multipart form is parsed (Starlette), and prometheus multiprocess files
            # if MMRNET_WORKERS > 1.
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: tmp
          emptyDir:
            # Two files of at most MMRNET_MAX_UPLOAD_BYTES (32 MiB) per request being parsed.
            sizeLimit: 256Mi
