"""What one segment request asks for and what the dataplane answers (no JSON here)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from service.contract import Condition, Modality
from service.dataplane.postprocess import Detections, ObjectMC
from service.dataplane.safety import PickPolicy
from service.dataplane.timing import StageTimer
from service.inference.session import ModelInfo
from service.perception.calibration import Intrinsics
from service.perception.consistency import RLE, MCScores
from service.perception.geometry import ObjectGeometry
from service.perception.sensor_health import Health
from service.settings import Settings


@dataclass(frozen=True)
class SegmentParams:
    """Per-request knobs, already validated (form fields over settings defaults)."""

    score_threshold: float
    mc_mask_threshold: float
    mc_box_threshold: float
    depth_scale: float | None
    include_unimodal: bool
    # The request's own calibration (form fields), already parsed; None: the settings'.
    intrinsics: Intrinsics | None = None
    camera_to_robot: tuple[tuple[float, ...], ...] | None = None  # 4x4 rows, rigid

    @classmethod
    def defaults(cls, settings: Settings, model_threshold: float) -> SegmentParams:
        """The parameters of a request that sets none of its own: the settings', with the
        model's own score threshold where the settings have none."""
        threshold = settings.score_threshold
        return cls(
            score_threshold=model_threshold if threshold is None else threshold,
            mc_mask_threshold=settings.mc_mask_threshold,
            mc_box_threshold=settings.mc_box_threshold,
            depth_scale=None,
            include_unimodal=False,
        )


# How an object is drawn and listed: pick-safe, unsafe by the multimodal check, or judged by
# the degraded-mode policy alone (one camera, no consistency check).
Verdict = Literal["safe", "unsafe", "degraded"]


@dataclass(frozen=True)
class Calibration:
    """What a request's 3D was computed with: intrinsics at the upload size, and where they
    came from; the camera-to-robot transform when there is one."""

    intrinsics: Intrinsics
    intrinsics_source: Literal["request", "settings"]
    camera_to_robot: np.ndarray | None  # [4, 4]
    camera_to_robot_source: Literal["request", "settings"] | None


@dataclass
class ObjectResult:
    """One fused object at the upload size, with its MC scores and pick-safety verdict."""

    id: int
    score: float
    box: list[float]  # xyxy upload pixels, rounded to 0.01
    area: int
    rle: RLE
    mc: ObjectMC | None  # None outside fused mode
    risk: float | None  # calibrated P(bad detection); None outside fused mode or without a model
    pick_safe: bool
    reasons: list[str]
    # 3D from the registered depth (fused and depth_only modes, with intrinsics); else None.
    geometry: ObjectGeometry | None = None

    @property
    def verdict(self) -> Verdict:
        if self.pick_safe:
            return "safe"
        degraded = all(r.startswith("degraded_") for r in self.reasons)
        return "degraded" if degraded else "unsafe"


@dataclass
class SegmentResult:
    request_id: str
    model: ModelInfo
    mode: Condition
    width: int
    height: int
    health: dict[Modality, Health]
    params: SegmentParams
    policy: PickPolicy  # the safety and degraded-mode policies the objects were judged by
    objects: list[ObjectResult]
    unimodal: dict[Modality, Detections]  # filled in fused mode
    mc: MCScores | None
    risk_features: np.ndarray | None  # [n_objects, len(risk.FEATURES)] in fused mode
    gate_weights: np.ndarray | None
    background: np.ndarray  # uint8 [h, w, 3] RGB at model size, for the overlay
    timer: StageTimer = field(default_factory=StageTimer)  # the request's stages
    calibration: Calibration | None = None  # None: no intrinsics anywhere
    # Why no object has 3D ("no_depth", "no_intrinsics"); None when the 3D stage ran.
    geometry_unavailable: str | None = None
    pick_order: list[int] = field(default_factory=list)  # object ids, first pick first
    rgb_sharpness: float | None = None  # the RGB frame's edge sharpness; None: no usable RGB

    @property
    def timings(self) -> dict[str, float]:
        """Seconds per stage (``timings_ms`` of the response, the stage-latency metric)."""
        return self.timer.times

    @property
    def n_unsafe(self) -> int:
        return sum(not o.pick_safe for o in self.objects)
