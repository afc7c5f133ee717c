"""Prometheus metrics (names in docs/contracts.md section 4).

Run one uvicorn worker per container and scale with replicas (the default). With
``--workers N > 1`` the service switches prometheus-client to multiprocess mode
(``PROMETHEUS_MULTIPROC_DIR``), so ``/metrics`` aggregates every worker.
"""

from __future__ import annotations

import os
from collections.abc import Mapping

from prometheus_client import (
    CONTENT_TYPE_LATEST,
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    generate_latest,
)
from prometheus_client.multiprocess import MultiProcessCollector

from service.contract import Condition, Modality
from service.dataplane.result import SegmentResult
from service.dataplane.safety import primary_reason
from service.inference.session import ModelInfo
from service.perception.sensor_health import Health

LATENCY_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.15, 0.2, 0.3, 0.5, 0.75, 1.0, 2.0, 5.0, 10.0)
MC_BUCKETS = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 0.95, 1.0)
# S_m per camera: clean levels differ by camera and scene (bundled model 0.4.2, mask S_m
# medians: RGB 0.77 / depth 0.74 on test, 0.67 / 0.69 on test-novel) and the silent-fault alert
# compares a camera with its own baseline, so the median must resolve a 20 % drop: 0.05 steps.
MODALITY_MC_BUCKETS = tuple(round(0.05 * k, 2) for k in range(1, 21))
# RGB edge sharpness (sensor_health.rgb_sharpness): clean simulated frames sit near 1.0 (5-95%:
# 0.89-1.11 on test-novel), a 1 px blur takes them to 0.4; the blur alert compares a camera's
# 10-minute median with its daily one, so 0.05 steps where frames live, coarser above.
SHARPNESS_BUCKETS = (*(round(0.05 * k, 2) for k in range(1, 31)), 1.75, 2.0, 2.5, 3.0)
# Pick risk is a probability whose operating point sits low (bundled model: 0.126): finer there.
RISK_BUCKETS = (0.01, 0.025, 0.05, 0.075, 0.1, 0.125, 0.15, 0.2, 0.25, 0.3, 0.4, 0.5, 0.6)
RISK_BUCKETS += (0.7, 0.8, 0.9, 1.0)


def latency_buckets(slo_s: float) -> tuple[float, ...]:
    """Default buckets plus an edge exactly at the SLO, so "under the SLO" is exact."""
    return tuple(sorted({*LATENCY_BUCKETS, float(slo_s)}))


class Metrics:
    """Every metric of the service, on its own registry (tests build several apps)."""

    def __init__(self, latency_slo_s: float) -> None:
        self.multiprocess = bool(os.environ.get("PROMETHEUS_MULTIPROC_DIR"))
        # Multiprocess mode: values live in mmap files; the registry is built at scrape time.
        reg = None if self.multiprocess else CollectorRegistry()
        self.registry = reg
        buckets = latency_buckets(latency_slo_s)
        p = "mmrnet_"
        self.requests = Counter(p + "requests", "HTTP requests", ["endpoint", "code"], registry=reg)
        self.request_duration = Histogram(
            p + "request_duration_seconds",
            "Request latency",
            ["endpoint"],
            buckets=buckets,
            registry=reg,
        )
        self.stage_duration = Histogram(
            p + "stage_duration_seconds",
            "Latency per pipeline stage",
            ["stage"],
            buckets=buckets,
            registry=reg,
        )
        self.object_mc = Histogram(
            p + "object_mc_score",
            "Per-object MC score",
            ["kind"],
            buckets=MC_BUCKETS,
            registry=reg,
        )
        self.image_mc = Histogram(
            p + "image_mc_score",
            "Image-level MC score",
            ["kind"],
            buckets=MC_BUCKETS,
            registry=reg,
        )
        # S_m of each camera: the image MC above averages the cameras, so a camera that is
        # silently wrong (its health check passes) only shows here (alert
        # MMRNetCameraSilentFault names it).
        self.modality_mc = Histogram(
            p + "modality_mc_score",
            "Per-modality image consistency S_m (a camera's pass against the fused output)",
            ["kind", "modality"],
            buckets=MODALITY_MC_BUCKETS,
            registry=reg,
        )
        self.rgb_sharpness = Histogram(
            p + "rgb_sharpness",
            "Edge sharpness of each usable RGB frame (mean |Laplacian| / mean gradient)",
            buckets=SHARPNESS_BUCKETS,
            registry=reg,
        )
        self.object_risk = Histogram(
            p + "object_risk",
            "Calibrated pick risk of fused-mode objects",
            buckets=RISK_BUCKETS,
            registry=reg,
        )
        self.segment_mode = Counter(
            p + "segment_mode", "Segment requests by mode", ["mode"], registry=reg
        )
        self.objects = Counter(p + "objects", "Objects returned", ["mode"], registry=reg)
        self.unsafe_objects = Counter(
            p + "unsafe_objects",
            "Objects not pick-safe, by primary reason",
            ["reason"],
            registry=reg,
        )
        self.modality_unavailable = Counter(
            p + "modality_unavailable",
            "Modalities missing or failing health checks",
            ["modality", "reason"],
            registry=reg,
        )
        self.in_flight = Gauge(
            p + "requests_in_flight",
            "Requests being served",
            registry=reg,
            multiprocess_mode="livesum",
        )
        self.rejected = Counter(
            p + "rejected_requests",
            "Requests refused by the bounded queue",
            ["reason"],
            registry=reg,
        )
        self.model_info = Gauge(
            p + "model_info",
            "The loaded model (value 1)",
            ["name", "version", "variant"],
            registry=reg,
            multiprocess_mode="liveall",
        )
        self.model_reloads = Counter(
            p + "model_reloads",
            "Model reloads (POST /v1/model/reload, SIGHUP) by outcome",
            ["outcome"],
            registry=reg,
        )

        # Optional capture of requests for labelling (service/dataplane/capture.py).
        self.captured = Counter(
            p + "captured", "Requests stored by the capture", ["reason"], registry=reg
        )
        self.capture_dropped = Counter(
            p + "capture_dropped",
            "Requests selected for capture but not stored",
            ["reason"],
            registry=reg,
        )
        self.capture_evicted = Counter(
            p + "capture_evicted",
            "Captured requests deleted to stay within the count and size bounds",
            registry=reg,
        )

    def render(self) -> tuple[bytes, str]:
        """The exposition text and its content type."""
        if self.multiprocess:
            reg = CollectorRegistry()
            MultiProcessCollector(reg)
            return generate_latest(reg), CONTENT_TYPE_LATEST
        return generate_latest(self.registry), CONTENT_TYPE_LATEST

    def model_served(self, info: ModelInfo, previous: ModelInfo | None = None) -> None:
        """``model_info`` names the model now serving, ``previous`` no longer: its series is
        set to 0, then removed (in multiprocess mode its file keeps the 0)."""
        labels = (info.name, info.version, info.variant)
        if previous is not None:
            old = (previous.name, previous.version, previous.variant)
            if old != labels:
                self.model_info.labels(*old).set(0)
                self.model_info.remove(*old)
        self.model_info.labels(*labels).set(1)

    def observe_unavailable(self, health: Mapping[Modality, Health]) -> None:
        """Count each modality that is missing or failed its checks, by reason."""
        for modality, h in health.items():
            if not h.ok:
                self.modality_unavailable.labels(modality.value, h.reason).inc()

    def observe_segment(self, result: SegmentResult) -> None:
        """Record one completed segment request."""
        for stage, seconds in result.timings.items():
            self.stage_duration.labels(stage).observe(seconds)
        self.segment_mode.labels(result.mode.value).inc()
        self.objects.labels(result.mode.value).inc(len(result.objects))
        self.observe_unavailable(result.health)
        for obj in result.objects:
            if obj.reasons:
                self.unsafe_objects.labels(primary_reason(obj.reasons)).inc()
            if obj.mc is not None:
                self.object_mc.labels("box").observe(obj.mc.box)
                self.object_mc.labels("mask").observe(obj.mc.mask)
            if obj.risk is not None and result.mode is Condition.FUSED:
                self.object_risk.observe(obj.risk)
        if result.rgb_sharpness is not None:
            self.rgb_sharpness.observe(result.rgb_sharpness)
        mc = result.mc
        if mc is not None and mc.box.image_mc is not None and mc.mask.image_mc is not None:
            self.image_mc.labels("box").observe(mc.box.image_mc)
            self.image_mc.labels("mask").observe(mc.mask.image_mc)
            for kind, scores in (("box", mc.box), ("mask", mc.mask)):
                for modality, s_m in scores.modality_mc.items():
                    if s_m is not None:
                        self.modality_mc.labels(kind, Modality(modality).value).observe(s_m)


class CaptureMetrics:
    """The capture's counters (``service.dataplane.capture.CaptureCounters``): the dataplane
    calls these from its writer thread and knows nothing of Prometheus."""

    def __init__(self, metrics: Metrics) -> None:
        self._m = metrics

    def stored(self, reason: str) -> None:
        self._m.captured.labels(reason).inc()

    def dropped(self, reason: str) -> None:
        self._m.capture_dropped.labels(reason).inc()

    def evicted(self, n: int) -> None:
        self._m.capture_evicted.inc(n)
