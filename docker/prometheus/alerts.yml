# Alert rules for the MMRNet inference service.
#
# Metric names are the ones in docs/contracts.md section 4 (the service's GET /metrics).
# Every alert here has a firing and a not-firing case in alerts_test.yml:
#   promtool check rules docker/prometheus/alerts.yml
#   promtool test rules docker/prometheus/alerts_test.yml
#
# Thresholds are the defaults an operator tunes per installation; each one is stated in the
# alert's description so the on-call person knows what was crossed. The runbook for each alert
# is in docs/operations.md ("Alerts").
groups:
  - name: mmrnet.recording
    rules:
      # Image-level multimodal consistency (MC) median per kind (box, mask) over 10 minutes.
      - record: mmrnet:image_mc_score:median10m
        expr: >
          histogram_quantile(0.5,
            sum by (job, kind, le) (rate(mmrnet_image_mc_score_bucket{job="mmrnet"}[10m])))
      # Per-camera image consistency S_m median per kind and modality over 10 minutes, and the
      # same over a day: the baseline MMRNetCameraSilentFault compares each camera with.
      - record: mmrnet:modality_mc_score:median10m
        expr: >
          histogram_quantile(0.5,
            sum by (job, kind, modality, le) (rate(mmrnet_modality_mc_score_bucket{job="mmrnet"}[10m])))
      - record: mmrnet:modality_mc_score:median1d
        expr: >
          histogram_quantile(0.5,
            sum by (job, kind, modality, le) (rate(mmrnet_modality_mc_score_bucket{job="mmrnet"}[1d])))
      # The RGB camera's edge sharpness, median over 10 minutes and over a day: the baseline
      # MMRNetRGBBlurred compares the camera with.
      - record: mmrnet:rgb_sharpness:median10m
        expr: >
          histogram_quantile(0.5, sum by (job, le) (rate(mmrnet_rgb_sharpness_bucket{job="mmrnet"}[10m])))
      - record: mmrnet:rgb_sharpness:median1d
        expr: >
          histogram_quantile(0.5, sum by (job, le) (rate(mmrnet_rgb_sharpness_bucket{job="mmrnet"}[1d])))
      # Fraction of detected objects flagged not safe to pick, over 10 minutes.
      - record: mmrnet:unsafe_object_ratio:rate10m
        expr: >
          sum by (job) (rate(mmrnet_unsafe_objects_total{job="mmrnet"}[10m]))
          /
          sum by (job) (rate(mmrnet_objects_total{job="mmrnet"}[10m]))
      # p95 request latency per endpoint over 5 minutes.
      - record: mmrnet:request_duration_seconds:p95_5m
        expr: >
          histogram_quantile(0.95,
            sum by (job, endpoint, le) (rate(mmrnet_request_duration_seconds_bucket{job="mmrnet"}[5m])))

  - name: mmrnet.alerts
    rules:
      - alert: MMRNetTargetDown
        expr: up{job="mmrnet"} == 0
        for: 1m
        labels:
          severity: critical
        annotations:
          summary: "MMRNet service {{ $labels.instance }} is down"
          description: >-
            Prometheus has failed to scrape {{ $labels.instance }} (job {{ $labels.job }})
            for more than 1 minute: the service is not running, not reachable, or /metrics is
            failing. Check the container (`docker compose ps mmrnet`, `docker compose logs mmrnet`),
            then GET /healthz and /readyz on the service. Until it is back, no segmentation
            requests are served and the pick cell must not rely on it.

      - alert: MMRNetTargetMissing
        expr: absent(up{job="mmrnet"})
        for: 5m
        labels:
          severity: critical
        annotations:
          summary: "No MMRNet scrape target is configured or discovered"
          description: >-
            Prometheus has had no `up` series for job "mmrnet" for 5 minutes, so none of the
            other MMRNet alerts can fire. Check the scrape_configs in prometheus.yml
            (target mmrnet:8000 in the compose stack) and Prometheus's /targets page.

      - alert: MMRNetImageMCLow
        expr: >
          histogram_quantile(0.5,
            sum by (job, kind, le) (rate(mmrnet_image_mc_score_bucket{job="mmrnet"}[10m])))
          < 0.5
          and on (job, kind)
          sum by (job, kind) (increase(mmrnet_image_mc_score_count{job="mmrnet"}[10m])) >= 10
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "Median image MC ({{ $labels.kind }}) is {{ $value | printf \"%.2f\" }}, below 0.5"
          description: >-
            Over the last 10 minutes the median image-level multimodal consistency score for
            {{ $labels.kind }} predictions was {{ $value | printf "%.2f" }} (threshold 0.5, at
            least 10 fused requests). The RGB and depth branches disagree about what is in the
            bin: typically one camera is degraded (dirty lens, exposure, depth holes,
            miscalibration) or the bin holds items the model has not learnt (new SKU,
            transparent or specular packaging). Open the reliability dashboard (GET /dashboard),
            look at recent requests' overlays and per-modality MC to see which sensor disagrees,
            and inspect that camera. If the items are new, collect scenes for retraining.

      # A camera that is silently wrong (misregistered, blurred, covered, glare) passes its
      # health check, so MMRNetModalityUnavailable stays quiet; its S_m (how well its own
      # pass agrees with the fused output) drops. Clean S_m differs by camera, scene and model
      # (bundled model, mask: RGB 0.77 / depth 0.74 on test, 0.67 / 0.69 on test-novel), so
      # each camera is compared with its own
      # median over the last day, not with one fixed threshold. Any health-check failure of
      # that camera in the window silences this alert: the fault is then not silent.
      - alert: MMRNetCameraSilentFault
        expr: >
          (
            histogram_quantile(0.5,
              sum by (job, modality, le) (rate(mmrnet_modality_mc_score_bucket{job="mmrnet", kind="mask"}[10m])))
            /
            histogram_quantile(0.5,
              sum by (job, modality, le) (rate(mmrnet_modality_mc_score_bucket{job="mmrnet", kind="mask"}[1d])))
          ) < 0.8
          and on (job, modality)
          sum by (job, modality) (increase(mmrnet_modality_mc_score_count{job="mmrnet", kind="mask"}[10m])) >= 10
          and on (job, modality)
          sum by (job, modality) (increase(mmrnet_modality_mc_score_count{job="mmrnet", kind="mask"}[1d])) >= 100
          unless on (job, modality)
          sum by (job, modality) (increase(mmrnet_modality_unavailable_total{job="mmrnet"}[10m])) > 0
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.modality }} camera consistency at {{ $value | humanizePercentage }} of its daily median, health OK"
          description: >-
            Over the last 10 minutes the median mask consistency S_m of the {{ $labels.modality }}
            camera (how well the model's {{ $labels.modality }}-only pass agrees with the fused
            output, at least 10 fused requests) was {{ $value | humanizePercentage }} of its
            median over the last day (threshold 80%), while every {{ $labels.modality }} image
            passed the sensor-health check. The camera is probably silently wrong: moved or
            misregistered against the other camera, out of focus, partly covered, glare, or a
            depth scale error. Pick risk rises for the objects it sees, so more picks are skipped.
            Open the reliability dashboard (GET /dashboard, "Image consistency per camera") to
            see when it started, look at a recent overlay, then inspect and clean the
            {{ $labels.modality }} camera and check its calibration. If both cameras fire at
            once, the bin contents changed (new items) or the cameras' registration broke.
            Right after a model change the daily baseline still holds the old model's values.

      # Blur (defocus, fog, a smeared lens) is the silent fault MC misses: the RGB-only pass
      # degrades with the fused one, so they still agree (docs/study/silent_faults.md). The
      # frame's edge sharpness sees it: on test-novel's simulated frames a 1 px blur takes the
      # median to 0.41 of clean, heavy glare (6 patches) to 0.70; lens cover, colour cast and
      # rolling exposure stay above 0.94. Its clean level depends on camera and scene, so, as
      # for S_m, the camera is compared with its own median over the last day.
      - alert: MMRNetRGBBlurred
        expr: >
          (
            histogram_quantile(0.5, sum by (job, le) (rate(mmrnet_rgb_sharpness_bucket{job="mmrnet"}[10m])))
            /
            histogram_quantile(0.5, sum by (job, le) (rate(mmrnet_rgb_sharpness_bucket{job="mmrnet"}[1d])))
          ) < 0.75
          and on (job)
          sum by (job) (increase(mmrnet_rgb_sharpness_count{job="mmrnet"}[10m])) >= 10
          and on (job)
          sum by (job) (increase(mmrnet_rgb_sharpness_count{job="mmrnet"}[1d])) >= 100
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "RGB camera sharpness at {{ $value | humanizePercentage }} of its daily median"
          description: >-
            Over the last 10 minutes the median edge sharpness of the RGB frames (at least 10
            usable frames) was {{ $value | humanizePercentage }} of its median over the last
            day (threshold 75%), while they passed the sensor-health check. The camera is
            probably out of focus, fogged or smeared, or large glare washes out its edges. MC
            does not catch blur (both passes degrade alike) although it costs mask accuracy,
            so pick_safe may pass objects it should not. Look at a recent overlay, clean the
            lens and check its focus. A new bin content or lighting can move the level too;
            the daily baseline then catches up within a day.

      - alert: MMRNetUnsafeObjectRateHigh
        # A healthy cell is not at zero: at the bundled model's operating point (risk >= 0.126)
        # 37% of objects are unsafe on 60 scenes each of test and test-novel (the card: 88% of
        # bad and 30-31% of good detections flagged), so the bound sits well above that.
        expr: >
          sum by (job) (rate(mmrnet_unsafe_objects_total{job="mmrnet"}[10m]))
          / sum by (job) (rate(mmrnet_objects_total{job="mmrnet"}[10m]))
          > 0.5
          and on (job)
          sum by (job) (increase(mmrnet_objects_total{job="mmrnet"}[10m])) >= 20
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "{{ $value | humanizePercentage }} of detected objects are not safe to pick"
          description: >-
            Over the last 10 minutes {{ $value | humanizePercentage }} of detected objects were
            flagged pick_safe=false (threshold 50%, at least 20 objects; about 37% is normal at
            the bundled model's operating point). Picks are being skipped, so throughput drops.
            See which reasons dominate in Grafana ("Unsafe objects by reason", metric
            mmrnet_unsafe_objects_total by reason) or on the reliability dashboard:
            risk_above_threshold or mc_*_below_threshold points to unfamiliar items or a sensor,
            image_mc_below_threshold to a whole frame gone wrong (see MMRNetCameraSilentFault),
            degraded_mode to a missing camera (see MMRNetModalityUnavailable).

      - alert: MMRNetModalityUnavailable
        expr: >
          sum by (job, modality) (rate(mmrnet_modality_unavailable_total{job="mmrnet"}[1m]))
          / on (job) group_left
          sum by (job) (rate(mmrnet_segment_mode_total{job="mmrnet"}[1m]))
          > 0.5
        for: 1m
        labels:
          severity: critical
        annotations:
          summary: "The {{ $labels.modality }} camera input has been unavailable for over 1 minute"
          description: >-
            For more than 1 minute most segmentation requests ({{ $value | humanizePercentage }})
            arrived without a usable {{ $labels.modality }} image (missing, undecodable, or
            rejected by the sensor-health check). The service runs in degraded single-modality
            mode: there is no multimodal consistency check, so the degraded-mode policy decides
            pick safety. Find the reason in mmrnet_modality_unavailable_total by reason or the
            "last failure" field on the reliability dashboard, then check the
            {{ $labels.modality }} camera, its cable and driver, and the client that uploads it.

      - alert: MMRNetLatencyP95High
        expr: >
          histogram_quantile(0.95,
            sum by (job, endpoint, le) (rate(mmrnet_request_duration_seconds_bucket{job="mmrnet", endpoint=~"/v1/segment.*"}[5m])))
          > 0.5
        for: 5m
        labels:
          severity: warning
        annotations:
          # The SLO is the service's MMRNET_LATENCY_SLO_S (default 0.5 s), which is also a bucket
          # edge of mmrnet_request_duration_seconds, so this comparison is exact. Keep them equal.
          summary: "p95 latency of {{ $labels.endpoint }} is {{ $value | humanizeDuration }} (SLO 0.5s)"
          description: >-
            The 95th percentile latency of {{ $labels.endpoint }} has been
            {{ $value | humanizeDuration }} over the last 5 minutes, above the 0.5 s SLO, for 5
            minutes. Check load (request rate and mmrnet_requests_in_flight in Grafana), which
            stage is slow (mmrnet_stage_duration_seconds by stage: inference usually dominates),
            and whether the host's CPU is shared with another job. Scale out replicas or reduce
            the upload resolution; if requests are also being rejected see MMRNetRequestsRejected.

      - alert: MMRNetRequestsRejected
        expr: >
          sum by (job, reason) (rate(mmrnet_rejected_requests_total{job="mmrnet"}[5m])) > 0
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "MMRNet is rejecting requests ({{ $labels.reason }})"
          description: >-
            For 5 minutes the service has been answering some requests with 503 + Retry-After
            (reason {{ $labels.reason }}, {{ $value | printf "%.2f" }} per second): its bounded
            inference queue is full, more requests arrive than it can process. Clients retry,
            so picks are delayed. Check the request rate and latency panels; add replicas or
            CPU, or lower the client request rate. A sudden rise in per-request latency
            (MMRNetLatencyP95High) is the usual cause.

      - alert: MMRNetServerErrors
        expr: >
          sum by (job) (rate(mmrnet_requests_total{job="mmrnet", code=~"5..", code!="503"}[5m]))
          / sum by (job) (rate(mmrnet_requests_total{job="mmrnet"}[5m]))
          > 0.05
        for: 5m
        labels:
          severity: critical
        annotations:
          summary: "{{ $value | humanizePercentage }} of MMRNet requests fail with a server error"
          description: >-
            Over the last 5 minutes {{ $value | humanizePercentage }} of requests ended with a
            5xx other than the overload 503 (threshold 5%). Bad input is answered with 4xx, so
            this is a bug or a broken model or runtime: read the service logs
            (`docker compose logs mmrnet`), check GET /v1/model and /readyz, and roll back to
            the last good image or model if it started after a deploy.
