"""What one segment request asks for and what the dataplane answers (no JSON here)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from service.contract import Condition, Modality
from service.dataplane.postprocess import Detections, ObjectMC
from service.dataplane.safety import PickPolicy
from service.inference.session import ModelInfo
from service.perception.consistency import RLE, MCScores
from service.perception.sensor_health import Health


@dataclass(frozen=True)
class SegmentParams:
    """Per-request knobs, already validated (form fields over settings defaults)."""

    score_threshold: float
    mc_mask_threshold: float
    mc_box_threshold: float
    depth_scale: float | None
    include_unimodal: bool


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
    timings: dict[str, float] = field(default_factory=dict)  # seconds per stage

    @property
    def n_unsafe(self) -> int:
        return sum(not o.pick_safe for o in self.objects)
