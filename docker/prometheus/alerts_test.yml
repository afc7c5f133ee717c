# promtool unit tests for alerts.yml: a firing and a not-firing case for every alert.
#   promtool test rules docker/prometheus/alerts_test.yml
rule_files:
  - alerts.yml

evaluation_interval: 15s

tests:
  # ---------------------------------------------------------------- MMRNetTargetDown
  - name: target down fires after 1 minute of failed scrapes
    interval: 1m
    input_series:
      - series: 'up{job="mmrnet", instance="mmrnet:8000"}'
        values: '1 0 0 0 0 0'
    alert_rule_test:
      - eval_time: 1m30s     # down for 30s: pending only
        alertname: MMRNetTargetDown
        exp_alerts: []
      - eval_time: 3m
        alertname: MMRNetTargetDown
        exp_alerts:
          - exp_labels:
              severity: critical
              job: mmrnet
              instance: mmrnet:8000
            exp_annotations:
              summary: "MMRNet service mmrnet:8000 is down"
              description: "Prometheus has failed to scrape mmrnet:8000 (job mmrnet) for more than 1 minute: the service is not running, not reachable, or /metrics is failing. Check the container (`docker compose ps mmrnet`, `docker compose logs mmrnet`), then GET /healthz and /readyz on the service. Until it is back, no segmentation requests are served and the pick cell must not rely on it."
      - eval_time: 3m
        alertname: MMRNetTargetMissing
        exp_alerts: []

  - name: target up does not fire
    interval: 1m
    input_series:
      - series: 'up{job="mmrnet", instance="mmrnet:8000"}'
        values: '1x10'
      - series: 'up{job="other", instance="other:9100"}'
        values: '0x10'
    alert_rule_test:
      - eval_time: 10m
        alertname: MMRNetTargetDown
        exp_alerts: []

  # ---------------------------------------------------------------- MMRNetTargetMissing
  - name: no mmrnet target at all fires after 5 minutes
    interval: 1m
    input_series:
      - series: 'up{job="prometheus", instance="localhost:9090"}'
        values: '1x10'
    alert_rule_test:
      - eval_time: 3m
        alertname: MMRNetTargetMissing
        exp_alerts: []
      - eval_time: 6m
        alertname: MMRNetTargetMissing
        exp_alerts:
          - exp_labels:
              severity: critical
              job: mmrnet
            exp_annotations:
              summary: "No MMRNet scrape target is configured or discovered"
              description: "Prometheus has had no `up` series for job \"mmrnet\" for 5 minutes, so none of the other MMRNet alerts can fire. Check the scrape_configs in prometheus.yml (target mmrnet:8000 in the compose stack) and Prometheus's /targets page."

  # ---------------------------------------------------------------- MMRNetImageMCLow
  # 6 fused requests a minute. Box MC all in (0.25, 0.5] -> median 0.375; mask MC all in
  # (0.75, 1] -> median 0.875. Only box fires.
  - name: low box MC median fires, healthy mask MC does not
    interval: 1m
    input_series:
      - series: 'mmrnet_image_mc_score_bucket{job="mmrnet", instance="mmrnet:8000", kind="box", le="0.25"}'
        values: '0x30'
      - series: 'mmrnet_image_mc_score_bucket{job="mmrnet", instance="mmrnet:8000", kind="box", le="0.5"}'
        values: '0+6x30'
      - series: 'mmrnet_image_mc_score_bucket{job="mmrnet", instance="mmrnet:8000", kind="box", le="0.75"}'
        values: '0+6x30'
      - series: 'mmrnet_image_mc_score_bucket{job="mmrnet", instance="mmrnet:8000", kind="box", le="1.0"}'
        values: '0+6x30'
      - series: 'mmrnet_image_mc_score_bucket{job="mmrnet", instance="mmrnet:8000", kind="box", le="+Inf"}'
        values: '0+6x30'
      - series: 'mmrnet_image_mc_score_count{job="mmrnet", instance="mmrnet:8000", kind="box"}'
        values: '0+6x30'
      - series: 'mmrnet_image_mc_score_bucket{job="mmrnet", instance="mmrnet:8000", kind="mask", le="0.25"}'
        values: '0x30'
      - series: 'mmrnet_image_mc_score_bucket{job="mmrnet", instance="mmrnet:8000", kind="mask", le="0.5"}'
        values: '0x30'
      - series: 'mmrnet_image_mc_score_bucket{job="mmrnet", instance="mmrnet:8000", kind="mask", le="0.75"}'
        values: '0x30'
      - series: 'mmrnet_image_mc_score_bucket{job="mmrnet", instance="mmrnet:8000", kind="mask", le="1.0"}'
        values: '0+6x30'
      - series: 'mmrnet_image_mc_score_bucket{job="mmrnet", instance="mmrnet:8000", kind="mask", le="+Inf"}'
        values: '0+6x30'
      - series: 'mmrnet_image_mc_score_count{job="mmrnet", instance="mmrnet:8000", kind="mask"}'
        values: '0+6x30'
    alert_rule_test:
      - eval_time: 8m        # low, but not yet for 10 minutes
        alertname: MMRNetImageMCLow
        exp_alerts: []
      - eval_time: 25m
        alertname: MMRNetImageMCLow
        exp_alerts:
          - exp_labels:
              severity: warning
              job: mmrnet
              kind: box
            exp_annotations:
              summary: "Median image MC (box) is 0.38, below 0.5"
              description: "Over the last 10 minutes the median image-level multimodal consistency score for box predictions was 0.38 (threshold 0.5, at least 10 fused requests). The RGB and depth branches disagree about what is in the bin: typically one camera is degraded (dirty lens, exposure, depth holes, miscalibration) or the bin holds items the model has not learnt (new SKU, transparent or specular packaging). Open the reliability dashboard (GET /dashboard), look at recent requests' overlays and per-modality MC to see which sensor disagrees, and inspect that camera. If the items are new, collect scenes for retraining."
    promql_expr_test:
      - expr: mmrnet:image_mc_score:median10m
        eval_time: 25m
        exp_samples:
          - labels: 'mmrnet:image_mc_score:median10m{job="mmrnet", kind="box"}'
            value: 0.375
          - labels: 'mmrnet:image_mc_score:median10m{job="mmrnet", kind="mask"}'
            value: 0.875

  - name: low MC on too few requests does not fire
    interval: 1m
    input_series:   # one fused request every 2 minutes: 5 per 10 minutes < 10
      - series: 'mmrnet_image_mc_score_bucket{job="mmrnet", instance="mmrnet:8000", kind="box", le="0.25"}'
        values: '0+0.5x30'
      - series: 'mmrnet_image_mc_score_bucket{job="mmrnet", instance="mmrnet:8000", kind="box", le="+Inf"}'
        values: '0+0.5x30'
      - series: 'mmrnet_image_mc_score_count{job="mmrnet", instance="mmrnet:8000", kind="box"}'
        values: '0+0.5x30'
    alert_rule_test:
      - eval_time: 25m
        alertname: MMRNetImageMCLow
        exp_alerts: []

  # ---------------------------------------------------------------- MMRNetUnsafeObjectRateHigh
  - name: 60% unsafe objects fires
    interval: 1m
    input_series:
      - series: 'mmrnet_objects_total{job="mmrnet", instance="mmrnet:8000", mode="fused"}'
        values: '0+10x30'
      - series: 'mmrnet_unsafe_objects_total{job="mmrnet", instance="mmrnet:8000", reason="risk_above_threshold"}'
        values: '0+5x30'
      - series: 'mmrnet_unsafe_objects_total{job="mmrnet", instance="mmrnet:8000", reason="degraded_mode"}'
        values: '0+1x30'
    alert_rule_test:
      - eval_time: 9m
        alertname: MMRNetUnsafeObjectRateHigh
        exp_alerts: []
      - eval_time: 25m
        alertname: MMRNetUnsafeObjectRateHigh
        exp_alerts:
          - exp_labels:
              severity: warning
              job: mmrnet
            exp_annotations:
              summary: "60% of detected objects are not safe to pick"
              description: "Over the last 10 minutes 60% of detected objects were flagged pick_safe=false (threshold 50%, at least 20 objects; about 37% is normal at the bundled model's operating point). Picks are being skipped, so throughput drops. See which reasons dominate in Grafana (\"Unsafe objects by reason\", metric mmrnet_unsafe_objects_total by reason) or on the reliability dashboard: risk_above_threshold or mc_*_below_threshold points to unfamiliar items or a sensor, image_mc_below_threshold to a whole frame gone wrong (see MMRNetCameraSilentFault), degraded_mode to a missing camera (see MMRNetModalityUnavailable)."

  - name: a healthy cell's 40% unsafe objects, or a high rate on few objects, does not fire
    interval: 1m
    input_series:
      - series: 'mmrnet_objects_total{job="mmrnet", instance="mmrnet:8000", mode="fused"}'
        values: '0+10x30'
      - series: 'mmrnet_unsafe_objects_total{job="mmrnet", instance="mmrnet:8000", reason="risk_above_threshold"}'
        values: '0+4x30'
      - series: 'mmrnet_objects_total{job="mmrnet", instance="mmrnet:8001", mode="fused"}'
        values: '0+1x30'
    alert_rule_test:
      - eval_time: 25m
        alertname: MMRNetUnsafeObjectRateHigh
        exp_alerts: []
    promql_expr_test:
      - expr: round(mmrnet:unsafe_object_ratio:rate10m, 0.001)   # 4 / (10 + 1)
        eval_time: 25m
        exp_samples:
          - labels: '{job="mmrnet"}'
            value: 0.364

  - name: all-unsafe objects on low volume does not fire
    interval: 1m
    input_series:   # 1 object a minute: 10 per 10 minutes < 20
      - series: 'mmrnet_objects_total{job="mmrnet", instance="mmrnet:8000", mode="rgb_only"}'
        values: '0+1x30'
      - series: 'mmrnet_unsafe_objects_total{job="mmrnet", instance="mmrnet:8000", reason="degraded_mode"}'
        values: '0+1x30'
    alert_rule_test:
      - eval_time: 25m
        alertname: MMRNetUnsafeObjectRateHigh
        exp_alerts: []

  # ---------------------------------------------------------------- MMRNetModalityUnavailable
  # One request every 15 s. From t=1m every request comes without usable depth.
  - name: depth camera failing for over a minute fires
    interval: 15s
    input_series:
      - series: 'mmrnet_segment_mode_total{job="mmrnet", instance="mmrnet:8000", mode="fused"}'
        values: '0 1 2 3 4x20'
      - series: 'mmrnet_segment_mode_total{job="mmrnet", instance="mmrnet:8000", mode="rgb_only"}'
        values: '0 0 0 0 0+1x20'
      - series: 'mmrnet_modality_unavailable_total{job="mmrnet", instance="mmrnet:8000", modality="depth", reason="invalid_depth"}'
        values: '0 0 0 0 0+1x20'
    alert_rule_test:
      - eval_time: 1m45s      # depth gone for 45 s: pending
        alertname: MMRNetModalityUnavailable
        exp_alerts: []
      - eval_time: 4m
        alertname: MMRNetModalityUnavailable
        exp_alerts:
          - exp_labels:
              severity: critical
              job: mmrnet
              modality: depth
            exp_annotations:
              summary: "The depth camera input has been unavailable for over 1 minute"
              description: "For more than 1 minute most segmentation requests (100%) arrived without a usable depth image (missing, undecodable, or rejected by the sensor-health check). The service runs in degraded single-modality mode: there is no multimodal consistency check, so the degraded-mode policy decides pick safety. Find the reason in mmrnet_modality_unavailable_total by reason or the \"last failure\" field on the reliability dashboard, then check the depth camera, its cable and driver, and the client that uploads it."

  - name: occasional modality failures do not fire
    interval: 15s
    input_series:   # 1 request in 4 lacks RGB: 25% < 50%
      - series: 'mmrnet_segment_mode_total{job="mmrnet", instance="mmrnet:8000", mode="fused"}'
        values: '0+3x40'
      - series: 'mmrnet_segment_mode_total{job="mmrnet", instance="mmrnet:8000", mode="depth_only"}'
        values: '0+1x40'
      - series: 'mmrnet_modality_unavailable_total{job="mmrnet", instance="mmrnet:8000", modality="rgb", reason="decode_error"}'
        values: '0+1x40'
    alert_rule_test:
      - eval_time: 8m
        alertname: MMRNetModalityUnavailable
        exp_alerts: []

  # ---------------------------------------------------------------- MMRNetRGBBlurred
  # One RGB frame every 15 s. For the first hour its sharpness is in (0.75, 1.0], then in
  # (0.25, 0.5]: at 85m the 10-minute median is 0.375 against a day median (240 sharp, 100
  # blurred) of 0.75 + 0.25 * 70 / 240 = 0.823, a ratio of 45.57%.
  - name: the RGB camera's sharpness dropping against its daily median fires
    interval: 15s
    input_series:
      - series: 'mmrnet_rgb_sharpness_bucket{job="mmrnet", instance="mmrnet:8000", le="0.25"}'
        values: '0x360'
      - series: 'mmrnet_rgb_sharpness_bucket{job="mmrnet", instance="mmrnet:8000", le="0.5"}'
        values: '0x240 1+1x119'
      - series: 'mmrnet_rgb_sharpness_bucket{job="mmrnet", instance="mmrnet:8000", le="0.75"}'
        values: '0x240 1+1x119'
      - series: 'mmrnet_rgb_sharpness_bucket{job="mmrnet", instance="mmrnet:8000", le="1.0"}'
        values: '0+1x360'
      - series: 'mmrnet_rgb_sharpness_bucket{job="mmrnet", instance="mmrnet:8000", le="+Inf"}'
        values: '0+1x360'
      - series: 'mmrnet_rgb_sharpness_count{job="mmrnet", instance="mmrnet:8000"}'
        values: '0+1x360'
    alert_rule_test:
      - eval_time: 55m       # sharp: quiet
        alertname: MMRNetRGBBlurred
        exp_alerts: []
      - eval_time: 72m       # the drop is 12 minutes old: pending
        alertname: MMRNetRGBBlurred
        exp_alerts: []
      - eval_time: 85m
        alertname: MMRNetRGBBlurred
        exp_alerts:
          - exp_labels:
              severity: warning
              job: mmrnet
            exp_annotations:
              summary: "RGB camera sharpness at 45.57% of its daily median"
              description: "Over the last 10 minutes the median edge sharpness of the RGB frames (at least 10 usable frames) was 45.57% of its median over the last day (threshold 75%), while they passed the sensor-health check. The camera is probably out of focus, fogged or smeared, or large glare washes out its edges. MC does not catch blur (both passes degrade alike) although it costs mask accuracy, so pick_safe may pass objects it should not. Look at a recent overlay, clean the lens and check its focus. A new bin content or lighting can move the level too; the daily baseline then catches up within a day."
    promql_expr_test:
      - expr: round(mmrnet:rgb_sharpness:median10m, 0.001)
        eval_time: 85m
        exp_samples:
          - labels: '{job="mmrnet"}'
            value: 0.375
      - expr: round(mmrnet:rgb_sharpness:median1d, 0.001)
        eval_time: 85m
        exp_samples:
          - labels: '{job="mmrnet"}'
            value: 0.823

  - name: a steadily soft RGB camera does not fire (its own baseline, not a fixed threshold)
    interval: 15s
    input_series:
      - series: 'mmrnet_rgb_sharpness_bucket{job="mmrnet", instance="mmrnet:8000", le="0.25"}'
        values: '0x360'
      - series: 'mmrnet_rgb_sharpness_bucket{job="mmrnet", instance="mmrnet:8000", le="0.5"}'
        values: '0+1x360'
      - series: 'mmrnet_rgb_sharpness_bucket{job="mmrnet", instance="mmrnet:8000", le="+Inf"}'
        values: '0+1x360'
      - series: 'mmrnet_rgb_sharpness_count{job="mmrnet", instance="mmrnet:8000"}'
        values: '0+1x360'
    alert_rule_test:
      - eval_time: 85m
        alertname: MMRNetRGBBlurred
        exp_alerts: []

  # ---------------------------------------------------------------- MMRNetCameraSilentFault
  # One fused request every 15 s, S_m (mask) per camera. For the first hour depth S_m is in
  # (0.5, 0.6], then in (0.3, 0.4]: at 85m its 10-minute median is 0.35 against a day median
  # (all 85 minutes: 240 clean, 100 faulty) of 0.5 + 0.1 * 70 / 240 = 0.529, a ratio of 66.14%.
  # RGB stays in (0.4, 0.5] all along: below any single fixed threshold one might pick, but
  # steady, so it does not fire.
  - name: depth consistency dropping while its health check passes fires, naming depth
    interval: 15s
    input_series:
      - series: 'mmrnet_modality_mc_score_bucket{job="mmrnet", instance="mmrnet:8000", kind="mask", modality="depth", le="0.3"}'
        values: '0x360'
      - series: 'mmrnet_modality_mc_score_bucket{job="mmrnet", instance="mmrnet:8000", kind="mask", modality="depth", le="0.4"}'
        values: '0x240 1+1x119'
      - series: 'mmrnet_modality_mc_score_bucket{job="mmrnet", instance="mmrnet:8000", kind="mask", modality="depth", le="0.5"}'
        values: '0x240 1+1x119'
      - series: 'mmrnet_modality_mc_score_bucket{job="mmrnet", instance="mmrnet:8000", kind="mask", modality="depth", le="0.6"}'
        values: '0+1x360'
      - series: 'mmrnet_modality_mc_score_bucket{job="mmrnet", instance="mmrnet:8000", kind="mask", modality="depth", le="+Inf"}'
        values: '0+1x360'
      - series: 'mmrnet_modality_mc_score_count{job="mmrnet", instance="mmrnet:8000", kind="mask", modality="depth"}'
        values: '0+1x360'
      - series: 'mmrnet_modality_mc_score_bucket{job="mmrnet", instance="mmrnet:8000", kind="mask", modality="rgb", le="0.3"}'
        values: '0x360'
      - series: 'mmrnet_modality_mc_score_bucket{job="mmrnet", instance="mmrnet:8000", kind="mask", modality="rgb", le="0.4"}'
        values: '0x360'
      - series: 'mmrnet_modality_mc_score_bucket{job="mmrnet", instance="mmrnet:8000", kind="mask", modality="rgb", le="0.5"}'
        values: '0+1x360'
      - series: 'mmrnet_modality_mc_score_bucket{job="mmrnet", instance="mmrnet:8000", kind="mask", modality="rgb", le="0.6"}'
        values: '0+1x360'
      - series: 'mmrnet_modality_mc_score_bucket{job="mmrnet", instance="mmrnet:8000", kind="mask", modality="rgb", le="+Inf"}'
        values: '0+1x360'
      - series: 'mmrnet_modality_mc_score_count{job="mmrnet", instance="mmrnet:8000", kind="mask", modality="rgb"}'
        values: '0+1x360'
    alert_rule_test:
      - eval_time: 72m       # the drop is 12 minutes old: pending
        alertname: MMRNetCameraSilentFault
        exp_alerts: []
      - eval_time: 85m
        alertname: MMRNetCameraSilentFault
        exp_alerts:
          - exp_labels:
              severity: warning
              job: mmrnet
              modality: depth
            exp_annotations:
              summary: "depth camera consistency at 66.14% of its daily median, health OK"
              description: "Over the last 10 minutes the median mask consistency S_m of the depth camera (how well the model's depth-only pass agrees with the fused output, at least 10 fused requests) was 66.14% of its median over the last day (threshold 80%), while every depth image passed the sensor-health check. The camera is probably silently wrong: moved or misregistered against the other camera, out of focus, partly covered, glare, or a depth scale error. Pick risk rises for the objects it sees, so more picks are skipped. Open the reliability dashboard (GET /dashboard, \"Image consistency per camera\") to see when it started, look at a recent overlay, then inspect and clean the depth camera and check its calibration. If both cameras fire at once, the bin contents changed (new items) or the cameras' registration broke. Right after a model change the daily baseline still holds the old model's values."
      - eval_time: 85m
        alertname: MMRNetModalityUnavailable
        exp_alerts: []
    promql_expr_test:
      - expr: round(mmrnet:modality_mc_score:median10m, 0.001)
        eval_time: 85m
        exp_samples:
          - labels: '{job="mmrnet", kind="mask", modality="depth"}'
            value: 0.35
          - labels: '{job="mmrnet", kind="mask", modality="rgb"}'
            value: 0.45
      - expr: round(mmrnet:modality_mc_score:median1d, 0.001)
        eval_time: 85m
        exp_samples:
          - labels: '{job="mmrnet", kind="mask", modality="depth"}'
            value: 0.529
          - labels: '{job="mmrnet", kind="mask", modality="rgb"}'
            value: 0.45

  # The same depth S_m drop, but from 60m two requests in three also arrive with a depth image
  # that fails its health check (rgb_only mode): the fault is not silent. The health alert
  # names the camera; the silent-fault alert stays quiet.
  - name: depth failing its health check fires the health alert, not the silent-fault alert
    interval: 15s
    input_series:
      - series: 'mmrnet_modality_mc_score_bucket{job="mmrnet", instance="mmrnet:8000", kind="mask", modality="depth", le="0.3"}'
        values: '0x360'
      - series: 'mmrnet_modality_mc_score_bucket{job="mmrnet", instance="mmrnet:8000", kind="mask", modality="depth", le="0.4"}'
        values: '0x240 1+1x119'
      - series: 'mmrnet_modality_mc_score_bucket{job="mmrnet", instance="mmrnet:8000", kind="mask", modality="depth", le="0.5"}'
        values: '0x240 1+1x119'
      - series: 'mmrnet_modality_mc_score_bucket{job="mmrnet", instance="mmrnet:8000", kind="mask", modality="depth", le="0.6"}'
        values: '0+1x360'
      - series: 'mmrnet_modality_mc_score_bucket{job="mmrnet", instance="mmrnet:8000", kind="mask", modality="depth", le="+Inf"}'
        values: '0+1x360'
      - series: 'mmrnet_modality_mc_score_count{job="mmrnet", instance="mmrnet:8000", kind="mask", modality="depth"}'
        values: '0+1x360'
      - series: 'mmrnet_segment_mode_total{job="mmrnet", instance="mmrnet:8000", mode="fused"}'
        values: '0+1x360'
      - series: 'mmrnet_segment_mode_total{job="mmrnet", instance="mmrnet:8000", mode="rgb_only"}'
        values: '0x240 2+2x119'
      - series: 'mmrnet_modality_unavailable_total{job="mmrnet", instance="mmrnet:8000", modality="depth", reason="depth_mostly_invalid"}'
        values: '0x240 2+2x119'
    alert_rule_test:
      - eval_time: 85m
        alertname: MMRNetCameraSilentFault
        exp_alerts: []
      - eval_time: 85m
        alertname: MMRNetModalityUnavailable
        exp_alerts:
          - exp_labels:
              severity: critical
              job: mmrnet
              modality: depth
            exp_annotations:
              summary: "The depth camera input has been unavailable for over 1 minute"
              description: "For more than 1 minute most segmentation requests (66.67%) arrived without a usable depth image (missing, undecodable, or rejected by the sensor-health check). The service runs in degraded single-modality mode: there is no multimodal consistency check, so the degraded-mode policy decides pick safety. Find the reason in mmrnet_modality_unavailable_total by reason or the \"last failure\" field on the reliability dashboard, then check the depth camera, its cable and driver, and the client that uploads it."

  # Depth S_m dips from (0.5, 0.6] to (0.4, 0.5]: 0.45 / 0.529 = 85% of its day median, above
  # 80%. RGB S_m collapses to (0.1, 0.2] but on one fused request every 2 minutes (5 in 10
  # minutes < 10).
  - name: a 15% dip, or a drop on too few requests, does not fire
    interval: 15s
    input_series:
      - series: 'mmrnet_modality_mc_score_bucket{job="mmrnet", instance="mmrnet:8000", kind="mask", modality="depth", le="0.4"}'
        values: '0x360'
      - series: 'mmrnet_modality_mc_score_bucket{job="mmrnet", instance="mmrnet:8000", kind="mask", modality="depth", le="0.5"}'
        values: '0x240 1+1x119'
      - series: 'mmrnet_modality_mc_score_bucket{job="mmrnet", instance="mmrnet:8000", kind="mask", modality="depth", le="0.6"}'
        values: '0+1x360'
      - series: 'mmrnet_modality_mc_score_bucket{job="mmrnet", instance="mmrnet:8000", kind="mask", modality="depth", le="+Inf"}'
        values: '0+1x360'
      - series: 'mmrnet_modality_mc_score_count{job="mmrnet", instance="mmrnet:8000", kind="mask", modality="depth"}'
        values: '0+1x360'
      - series: 'mmrnet_modality_mc_score_bucket{job="mmrnet", instance="mmrnet:8000", kind="mask", modality="rgb", le="0.1"}'
        values: '0x360'
      - series: 'mmrnet_modality_mc_score_bucket{job="mmrnet", instance="mmrnet:8000", kind="mask", modality="rgb", le="0.2"}'
        values: '0x240 0.125+0.125x119'
      - series: 'mmrnet_modality_mc_score_bucket{job="mmrnet", instance="mmrnet:8000", kind="mask", modality="rgb", le="0.4"}'
        values: '0+0x240 0.125+0.125x119'
      - series: 'mmrnet_modality_mc_score_bucket{job="mmrnet", instance="mmrnet:8000", kind="mask", modality="rgb", le="0.5"}'
        values: '0+1x240 240.125+0.125x119'
      - series: 'mmrnet_modality_mc_score_bucket{job="mmrnet", instance="mmrnet:8000", kind="mask", modality="rgb", le="+Inf"}'
        values: '0+1x240 240.125+0.125x119'
      - series: 'mmrnet_modality_mc_score_count{job="mmrnet", instance="mmrnet:8000", kind="mask", modality="rgb"}'
        values: '0+1x240 240.125+0.125x119'
    alert_rule_test:
      - eval_time: 85m
        alertname: MMRNetCameraSilentFault
        exp_alerts: []
    promql_expr_test:
      - expr: round(mmrnet:modality_mc_score:median10m, 0.001)
        eval_time: 85m
        exp_samples:
          - labels: '{job="mmrnet", kind="mask", modality="depth"}'
            value: 0.45
          - labels: '{job="mmrnet", kind="mask", modality="rgb"}'
            value: 0.15

  # ---------------------------------------------------------------- MMRNetLatencyP95High
  - name: slow segment endpoint fires
    interval: 1m
    input_series:   # every /v1/segment request takes 2.5-5 s
      - series: 'mmrnet_request_duration_seconds_bucket{job="mmrnet", instance="mmrnet:8000", endpoint="/v1/segment", le="0.5"}'
        values: '0x20'
      - series: 'mmrnet_request_duration_seconds_bucket{job="mmrnet", instance="mmrnet:8000", endpoint="/v1/segment", le="1.0"}'
        values: '0x20'
      - series: 'mmrnet_request_duration_seconds_bucket{job="mmrnet", instance="mmrnet:8000", endpoint="/v1/segment", le="2.5"}'
        values: '0x20'
      - series: 'mmrnet_request_duration_seconds_bucket{job="mmrnet", instance="mmrnet:8000", endpoint="/v1/segment", le="5.0"}'
        values: '0+10x20'
      - series: 'mmrnet_request_duration_seconds_bucket{job="mmrnet", instance="mmrnet:8000", endpoint="/v1/segment", le="+Inf"}'
        values: '0+10x20'
    alert_rule_test:
      - eval_time: 4m
        alertname: MMRNetLatencyP95High
        exp_alerts: []
      - eval_time: 12m
        alertname: MMRNetLatencyP95High
        exp_alerts:
          - exp_labels:
              severity: warning
              job: mmrnet
              endpoint: /v1/segment
            exp_annotations:
              summary: "p95 latency of /v1/segment is 4.875s (SLO 0.5s)"
              description: "The 95th percentile latency of /v1/segment has been 4.875s over the last 5 minutes, above the 0.5 s SLO, for 5 minutes. Check load (request rate and mmrnet_requests_in_flight in Grafana), which stage is slow (mmrnet_stage_duration_seconds by stage: inference usually dominates), and whether the host's CPU is shared with another job. Scale out replicas or reduce the upload resolution; if requests are also being rejected see MMRNetRequestsRejected."

  - name: fast segment endpoint does not fire, slow non-segment endpoints are ignored
    interval: 1m
    input_series:
      - series: 'mmrnet_request_duration_seconds_bucket{job="mmrnet", instance="mmrnet:8000", endpoint="/v1/segment", le="0.25"}'
        values: '0x20'
      - series: 'mmrnet_request_duration_seconds_bucket{job="mmrnet", instance="mmrnet:8000", endpoint="/v1/segment", le="0.5"}'
        values: '0+10x20'
      - series: 'mmrnet_request_duration_seconds_bucket{job="mmrnet", instance="mmrnet:8000", endpoint="/v1/segment", le="+Inf"}'
        values: '0+10x20'
      - series: 'mmrnet_request_duration_seconds_bucket{job="mmrnet", instance="mmrnet:8000", endpoint="/metrics", le="5.0"}'
        values: '0x20'
      - series: 'mmrnet_request_duration_seconds_bucket{job="mmrnet", instance="mmrnet:8000", endpoint="/metrics", le="+Inf"}'
        values: '0+10x20'
    alert_rule_test:
      - eval_time: 15m
        alertname: MMRNetLatencyP95High
        exp_alerts: []
    promql_expr_test:
      - expr: round(mmrnet:request_duration_seconds:p95_5m{endpoint="/v1/segment"}, 0.001)
        eval_time: 15m
        exp_samples:
          - labels: '{job="mmrnet", endpoint="/v1/segment"}'
            value: 0.488

  # ---------------------------------------------------------------- MMRNetRequestsRejected
  - name: sustained queue-full rejections fire
    interval: 1m
    input_series:
      - series: 'mmrnet_rejected_requests_total{job="mmrnet", instance="mmrnet:8000", reason="queue_full"}'
        values: '0+6x20'
    alert_rule_test:
      - eval_time: 3m
        alertname: MMRNetRequestsRejected
        exp_alerts: []
      - eval_time: 10m
        alertname: MMRNetRequestsRejected
        exp_alerts:
          - exp_labels:
              severity: warning
              job: mmrnet
              reason: queue_full
            exp_annotations:
              summary: "MMRNet is rejecting requests (queue_full)"
              description: "For 5 minutes the service has been answering some requests with 503 + Retry-After (reason queue_full, 0.10 per second): its bounded inference queue is full, more requests arrive than it can process. Clients retry, so picks are delayed. Check the request rate and latency panels; add replicas or CPU, or lower the client request rate. A sudden rise in per-request latency (MMRNetLatencyP95High) is the usual cause."

  - name: a single burst of rejections does not fire
    interval: 1m
    input_series:
      - series: 'mmrnet_rejected_requests_total{job="mmrnet", instance="mmrnet:8000", reason="queue_full"}'
        values: '0 0 0 3 3 3 3 3 3 3 3 3 3 3 3 3 3 3 3 3'
    alert_rule_test:
      - eval_time: 7m
        alertname: MMRNetRequestsRejected
        exp_alerts: []
      - eval_time: 12m
        alertname: MMRNetRequestsRejected
        exp_alerts: []

  # ---------------------------------------------------------------- MMRNetServerErrors
  - name: internal errors on 9% of requests fire
    interval: 1m
    input_series:
      - series: 'mmrnet_requests_total{job="mmrnet", instance="mmrnet:8000", endpoint="/v1/segment", code="200"}'
        values: '0+60x20'
      - series: 'mmrnet_requests_total{job="mmrnet", instance="mmrnet:8000", endpoint="/v1/segment", code="500"}'
        values: '0+6x20'
    alert_rule_test:
      - eval_time: 12m
        alertname: MMRNetServerErrors
        exp_alerts:
          - exp_labels:
              severity: critical
              job: mmrnet
            exp_annotations:
              summary: "9.091% of MMRNet requests fail with a server error"
              description: "Over the last 5 minutes 9.091% of requests ended with a 5xx other than the overload 503 (threshold 5%). Bad input is answered with 4xx, so this is a bug or a broken model or runtime: read the service logs (`docker compose logs mmrnet`), check GET /v1/model and /readyz, and roll back to the last good image or model if it started after a deploy."

  - name: overload 503s and client 4xx are not server errors
    interval: 1m
    input_series:
      - series: 'mmrnet_requests_total{job="mmrnet", instance="mmrnet:8000", endpoint="/v1/segment", code="200"}'
        values: '0+60x20'
      - series: 'mmrnet_requests_total{job="mmrnet", instance="mmrnet:8000", endpoint="/v1/segment", code="503"}'
        values: '0+30x20'
      - series: 'mmrnet_requests_total{job="mmrnet", instance="mmrnet:8000", endpoint="/v1/segment", code="422"}'
        values: '0+30x20'
    alert_rule_test:
      - eval_time: 12m
        alertname: MMRNetServerErrors
        exp_alerts: []
