"""Service settings: one pydantic-settings class, every field overridable as ``MMRNET_<FIELD>``."""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import Literal

from pydantic import AnyHttpUrl, Field, SecretStr, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from service.perception.risk import risk_path_beside

REPO_ROOT = Path(__file__).resolve().parent.parent
DEFAULT_MODEL_PATH = REPO_ROOT / "models" / "mmrnet_default.onnx"


class Settings(BaseSettings):
    """Configuration of the inference service (env prefix ``MMRNET_``, e.g. ``MMRNET_PORT``)."""

    model_config = SettingsConfigDict(env_prefix="MMRNET_", extra="ignore", frozen=True)

    # --- model and runtime -------------------------------------------------------------
    model_path: Path = DEFAULT_MODEL_PATH
    # Set explicitly: onnxruntime's default (all cores) oversubscribes a shared host.
    intra_op_threads: int = Field(2, ge=1)
    inter_op_threads: int = Field(1, ge=1)
    providers: list[str] = ["CPUExecutionProvider"]
    # OpenCV threads per call. The service already runs a request's RGB and depth side by
    # side; OpenCV's own pool on top of that only contends (measured: both chains 10.7 ms
    # with OpenCV's default vs 8.8 ms with 1 at 480x640).
    opencv_threads: int = Field(1, ge=1)
    warmup_runs: int = Field(2, ge=0)

    # --- server -------------------------------------------------------------------------
    host: str = "0.0.0.0"
    port: int = Field(8000, ge=1, le=65535)
    workers: int = Field(1, ge=1)
    shutdown_grace_s: float = Field(20.0, ge=0)
    log_level: str = "info"

    # --- decisions ----------------------------------------------------------------------
    # Detections below this take no part in the response or MC; `mmrnet eval` uses the same
    # default, so offline MC figures describe what the service returns. None: the model's own.
    score_threshold: float | None = Field(0.5, ge=0, le=1)
    # With both modalities: "risk" (default) judges each object by its calibrated pick risk
    # against the operating point fitted with the model (its <model>.risk.json), behind the
    # risk file's frame guard on image mask MC; "mc" by the MC thresholds below, the paper's
    # rule. Both operating points come from one rule on val-novel. For model 0.4.2 on
    # test-novel the risk blocks 31% of good picks against 52%, catching 88% of bad against
    # 94%; under silent faults (docs/study/silent_faults.md) it passes 4% of bad with a depth
    # fault and 10% with an RGB fault (9% clean), the MC rule 2-3%. docs/api.md.
    safety_policy: Literal["risk", "mc"] = "risk"
    # The risk model; None = beside the ONNX model as <model stem>.risk.json.
    risk_path: Path | None = None
    # From docs/study/report.md (model 0.4.2): the lowest threshold that flags >= 90% of bad
    # detections on val-novel, the pick risk's rule (`mmrnet study`; the release script stops
    # until this default is the study's).
    mc_mask_threshold: float = Field(0.77, ge=0, le=1)
    mc_box_threshold: float = Field(0.5, ge=0, le=1)
    # One modality left: "unsafe" marks every object unsafe (conservative); "score" keeps
    # objects whose detection score reaches degraded_score_threshold.
    degraded_policy: Literal["unsafe", "score"] = "unsafe"
    degraded_score_threshold: float = Field(0.95, ge=0, le=1)

    @property
    def resolved_risk_path(self) -> Path:
        """Where the risk model is read from."""
        return self.risk_path or risk_path_beside(self.model_path)

    # --- depth input --------------------------------------------------------------------
    depth_png_scale_m: float = Field(0.001, gt=0)  # metres per unit of a 16-bit PNG (mm)
    # The valid depth range and depth_max_invalid_fraction (below) are the model's, from its
    # ONNX metadata (these defaults are what models without it were trained with). Set, they
    # may only restate the model's: a contradicting value refuses the start (never ready).
    depth_min_m: float = Field(0.05, ge=0)
    depth_max_m: float = Field(5.0, gt=0)
    # The issue treats NaN/inf in a float depth upload as bad input (422); a camera that marks
    # holes with NaN can set this to treat them as invalid pixels instead.
    depth_nonfinite_as_invalid: bool = False
    # Same aspect ratio within this relative tolerance: depth is resized to the RGB size.
    # (RGB of any aspect ratio is letterboxed into the model input, never squashed.)
    aspect_tolerance: float = Field(0.01, ge=0, le=0.2)
    # The short side a dynamic-input model is fed at, pixels (None: the size it was trained at,
    # ModelInfo.short_side). Model time grows with its square (bench/bench_service.py).
    input_short_side: int | None = Field(None, ge=64, le=1440)

    # --- sensor health ------------------------------------------------------------------
    rgb_dark_level: int = Field(16, ge=0, le=255)  # a pixel whose brightest channel is <= this
    rgb_black_fraction: float = Field(0.98, gt=0, le=1)
    rgb_bright_level: int = Field(250, ge=0, le=255)  # a pixel whose darkest channel is >= this
    rgb_saturated_fraction: float = Field(0.9, gt=0, le=1)
    rgb_constant_std: float = Field(2.0, ge=0)  # grey-level std below this: frozen/flat frame
    depth_max_invalid_fraction: float = Field(0.9, gt=0, le=1)
    depth_constant_range_m: float = Field(1e-4, ge=0)

    # --- limits -------------------------------------------------------------------------
    max_upload_bytes: int = Field(32 * 1024 * 1024, ge=1024)
    max_pixels: int = Field(4096 * 4096, ge=1)
    request_timeout_s: float = Field(10.0, gt=0)
    max_concurrency: int = Field(1, ge=1)  # model calls at once (each uses intra_op_threads)
    max_queue: int = Field(8, ge=0)  # requests waiting for a slot; beyond it: 503
    retry_after_s: int = Field(1, ge=1)

    # --- hostile and unlucky clients (docs/operations.md, "Limits and timeouts") ----------
    # The body is read before a request takes an inference slot, under its own deadline and a
    # minimum rate, so a stalled upload costs a connection, never another client's slot.
    upload_timeout_s: float = Field(10.0, gt=0)
    upload_min_bytes_per_s: int = Field(32 * 1024, ge=0)  # 0: no rate floor
    upload_rate_grace_s: float = Field(2.0, ge=0)  # the rate is checked after this long
    # Upload bytes held at once by all requests (memory + spool files); beyond it: 503.
    max_upload_bytes_in_flight: int = Field(128 * 1024 * 1024, ge=1024)
    # uvicorn: a connection must finish its request headers within header_timeout_s (from
    # connect or from the end of the previous response); idle keep-alive connections close
    # after keepalive_timeout_s; past max_connections a new connection gets a JSON 503.
    header_timeout_s: float = Field(10.0, gt=0)
    keepalive_timeout_s: int = Field(5, ge=1)
    max_connections: int = Field(64, ge=1)
    # Overlays are drawn with their longer side at most this (uploads up to 4096 px would
    # cost seconds and ~100 MB each); rendered PNGs of the window are cached up to the bytes.
    overlay_max_side: int = Field(1024, ge=64)
    overlay_cache_bytes: int = Field(32 * 1024 * 1024, ge=0)

    # --- 3D for the robot cell (docs/api.md, "3D per object") -----------------------------
    # Camera intrinsics used when a request sends none: JSON {"fx", "fy", "cx", "cy"} in
    # pixels of the uploaded image, or with "width" and "height" (the size they were
    # calibrated at) to be scaled to each upload. Unset: no 3D unless the request sends them.
    intrinsics: dict[str, float] | None = None
    # Camera-to-robot-base 4x4 rigid transform (metres), used when a request sends none:
    # points then also come back in the robot's frame.
    camera_to_robot: list[list[float]] | None = None
    # A suction cup of this radius must fit inside the mask on a patch whose points lie
    # within pick_flatness_mm (RMS) of a plane; ~2-3x the depth noise of a good RGB-D camera
    # at 1 m, below the sagitta of a 1 cm disc on a box's edge.
    pick_cup_radius_m: float = Field(0.01, gt=0, le=0.2)
    pick_flatness_mm: float = Field(3.0, gt=0)
    # Below this share of mask pixels with valid depth there is no pick point (not a guess).
    pick_min_valid_fraction: float = Field(0.5, ge=0, le=1)
    # pick_order: objects whose risk falls in the same band of this width count as equally
    # risky and are ordered top-most first.
    pick_risk_band: float = Field(0.05, gt=0, le=1)

    # --- access, observability, dashboard -----------------------------------------------
    api_key: SecretStr | None = None
    latency_slo_s: float = Field(0.5, gt=0)  # becomes a histogram bucket edge
    request_window: int = Field(100, ge=0)
    dashboard_dir: Path = REPO_ROOT / "dashboard"

    # --- capture for labelling (docs/operations.md, "Capture"; off without a directory) ---
    # Requests whose image mask MC is below capture_mc_threshold, or with an object whose pick
    # risk reaches capture_risk_threshold, plus capture_sample_fraction of the rest (so the
    # set is not only failures), are stored with both inputs in the dataset layout.
    capture_dir: Path | None = None
    # 0.5: the MMRNetImageMCLow threshold; clean frames of the bundled model sit near 0.75.
    capture_mc_threshold: float = Field(0.5, ge=0, le=1)
    # 0.5: more likely bad than good. The operating point (0.083) would keep most frames.
    capture_risk_threshold: float = Field(0.5, ge=0, le=1)
    capture_sample_fraction: float = Field(0.01, ge=0, le=1)
    capture_max_count: int = Field(1000, ge=1)  # scenes kept; the oldest go first
    capture_max_bytes: int = Field(1024**3, ge=1024 * 1024)  # image + response bytes kept
    # Captures waiting for the writer; beyond it they are dropped (and counted), never waited
    # for. Each holds its two uploads, so this also bounds the memory capture may take.
    capture_queue_size: int = Field(8, ge=1)

    # --- tracing (docs/operations.md, "Tracing"; needs the `tracing` extra) ----------------
    # A server span per request, a child span per stage of timings_ms, batched to an OTLP/HTTP
    # collector; the response's X-Trace-Id names the trace. Off: no OpenTelemetry work at all.
    tracing_enabled: bool = False
    # The collector's traces URL, e.g. http://otel-collector:4318/v1/traces. None: the OTLP
    # exporter's own OTEL_EXPORTER_OTLP_TRACES_ENDPOINT / OTEL_EXPORTER_OTLP_ENDPOINT, else
    # http://localhost:4318/v1/traces.
    tracing_otlp_endpoint: AnyHttpUrl | None = None
    tracing_service_name: str = Field("mmrnet", min_length=1)  # the spans' service.name

    @model_validator(mode="after")
    def _check_depth_range(self) -> Settings:
        if self.depth_min_m >= self.depth_max_m:
            raise ValueError("depth_min_m must be below depth_max_m")
        return self

    @model_validator(mode="after")
    def _check_calibration(self) -> Settings:
        # Checked at start-up, so a bad default fails the deploy rather than every request.
        from service.perception.calibration import parse_intrinsics, parse_rigid_transform

        if self.intrinsics is not None:
            try:
                parse_intrinsics(self.intrinsics)
            except ValueError as exc:
                raise ValueError(f"MMRNET_INTRINSICS: {exc}") from None
        if self.camera_to_robot is not None:
            try:
                parse_rigid_transform(self.camera_to_robot)
            except ValueError as exc:
                raise ValueError(f"MMRNET_CAMERA_TO_ROBOT: {exc}") from None
        return self


@lru_cache
def get_settings() -> Settings:
    """The process-wide settings, read from the environment once."""
    return Settings()
