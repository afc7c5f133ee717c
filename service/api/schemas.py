"""Response shapes of the JSON endpoints, built from dataplane results (they also document the
API in /docs)."""

from __future__ import annotations

from collections.abc import Mapping
from datetime import UTC, datetime
from typing import TYPE_CHECKING, Any, Self

import numpy as np
from pydantic import BaseModel

from service.api.geometry_schemas import Camera, ObjectGeometry
from service.contract import Condition, Modality
from service.dataplane import postprocess
from service.dataplane.result import ObjectResult, SegmentParams, SegmentResult, Verdict
from service.dataplane.safety import DegradedPolicy, PickPolicy, SafetyPolicy
from service.dataplane.segment import pick_policy
from service.dataplane.window import WindowEntry
from service.inference.provenance import card_summary
from service.inference.session import ModelInfo
from service.perception.consistency import MCScores
from service.perception.sensor_health import Health, Status
from service.settings import Settings

if TYPE_CHECKING:  # state -> tracing -> schemas: imported for the annotations only
    from service.api.state import ServedModel


def timings_ms(timings: Mapping[str, float], total_s: float) -> dict[str, float]:
    """Stage times (seconds) in milliseconds, plus the request's ``total``."""
    out = {k: round(v * 1000, 2) for k, v in timings.items()}
    out["total"] = round(total_s * 1000, 2)
    return out


class ErrorDetail(BaseModel):
    code: str
    message: str


class ErrorResponse(BaseModel):
    error: ErrorDetail


class RLE(BaseModel):
    size: list[int]  # [height, width]
    counts: str  # COCO compressed RLE


class HealthSummary(BaseModel):
    status: Status
    reason: str | None = None


class ModalityHealth(HealthSummary):
    detail: str | None = None

    @classmethod
    def of(cls, health: Mapping[Modality, Health]) -> dict[Modality, ModalityHealth]:
        return {
            m: cls(status=h.status, reason=h.reason, detail=h.detail) for m, h in health.items()
        }


class ObjectMC(BaseModel):
    box: float
    mask: float
    box_per_modality: dict[Modality, float]
    mask_per_modality: dict[Modality, float]

    @classmethod
    def of(cls, mc: postprocess.ObjectMC | None) -> Self | None:
        if mc is None:
            return None
        return cls(
            box=mc.box,
            mask=mc.mask,
            box_per_modality=mc.box_per_modality,
            mask_per_modality=mc.mask_per_modality,
        )


class ImageMCSummary(BaseModel):
    box: float
    mask: float


class ImageMC(ImageMCSummary):
    box_per_modality: dict[Modality, float | None]
    mask_per_modality: dict[Modality, float | None]

    @classmethod
    def of(cls, mc: MCScores | None) -> Self | None:
        """None outside fused mode and when the fused pass found no object."""
        if mc is None or mc.box.image_mc is None or mc.mask.image_mc is None:
            return None
        return cls(
            box=mc.box.image_mc,
            mask=mc.mask.image_mc,
            box_per_modality={Modality(m): v for m, v in mc.box.modality_mc.items()},
            mask_per_modality={Modality(m): v for m, v in mc.mask.modality_mc.items()},
        )


class SegmentObject(BaseModel):
    id: int
    score: float
    box: list[float]  # xyxy, pixels of the uploaded image
    area: int  # mask pixels
    mask: RLE
    mc: ObjectMC | None  # null outside fused mode
    risk: float | None  # calibrated P(bad detection); null outside fused mode or with policy mc
    pick_safe: bool
    reasons: list[str]
    verdict: Verdict  # safe | unsafe (multimodal check) | degraded (one camera: its policy)
    geometry: ObjectGeometry | None  # null without depth or intrinsics

    @classmethod
    def of(cls, o: ObjectResult, to_robot: np.ndarray | None = None) -> Self:
        return cls(
            id=o.id,
            score=o.score,
            box=o.box,
            area=o.area,
            mask=RLE.model_validate(o.rle),
            mc=ObjectMC.of(o.mc),
            risk=o.risk,
            pick_safe=o.pick_safe,
            reasons=o.reasons,
            verdict=o.verdict,
            geometry=ObjectGeometry.of(o.geometry, to_robot),
        )


class Detection(BaseModel):
    id: int
    score: float
    box: list[float]
    area: int
    mask: RLE

    @classmethod
    def all_of(cls, d: postprocess.Detections) -> list[Self]:
        return [
            cls(
                id=k,
                score=float(d.scores[k]),
                box=[round(float(v), 2) for v in d.boxes[k]],
                area=int(d.areas[k]),
                mask=RLE.model_validate(d.rles[k]),
            )
            for k in range(len(d))
        ]


class ModelRef(BaseModel):
    name: str
    version: str
    variant: str
    precision: str  # "float32", or "int8" for the quantized file of the same weights

    @classmethod
    def of(cls, info: ModelInfo) -> Self:
        return cls(
            name=info.name, version=info.version, variant=info.variant, precision=info.precision
        )


class ImageSize(BaseModel):
    width: int
    height: int


class PickThresholds(BaseModel):
    score: float
    safety_policy: SafetyPolicy
    risk: float | None  # the operating point: unsafe at risk >= this (the "risk" policy)
    # The risk policy's frame guard: below this image mask MC no object of the frame is safe.
    image_mc: float | None
    mc_mask: float
    mc_box: float
    degraded_policy: DegradedPolicy

    @classmethod
    def of(cls, params: SegmentParams, policy: PickPolicy) -> Self:
        return cls(
            score=params.score_threshold,
            safety_policy=policy.safety_policy,
            risk=policy.risk_threshold,
            image_mc=policy.image_mc_threshold,
            mc_mask=params.mc_mask_threshold,
            mc_box=params.mc_box_threshold,
            degraded_policy=policy.degraded_policy,
        )


class Thresholds(PickThresholds):
    depth_scale: float | None

    @classmethod
    def of(cls, params: SegmentParams, policy: PickPolicy) -> Self:
        pick = PickThresholds.of(params, policy)
        return cls(**pick.model_dump(), depth_scale=params.depth_scale)


class SegmentResponse(BaseModel):
    request_id: str
    model: ModelRef
    image: ImageSize
    mode: Condition
    health: dict[Modality, ModalityHealth]
    thresholds: Thresholds
    camera: Camera | None  # the calibration the 3D used; null: none given or configured
    geometry_unavailable: str | None  # no_depth | no_intrinsics: why no object has 3D
    image_mc: ImageMC | None
    n_objects: int
    n_unsafe: int
    pick_order: list[int]  # ids of pick-safe objects with a pick point, first pick first
    objects: list[SegmentObject]
    unimodal: dict[Modality, list[Detection]] | None = None  # with include_unimodal=true
    timings_ms: dict[str, float]

    @classmethod
    def from_result(cls, result: SegmentResult, total_s: float | None = None) -> Self:
        """The body of ``POST /v1/segment``. ``timings_ms`` gets its ``total`` from ``total_s``;
        without it (the body is built before the request's wall time is known) it stays empty
        until the route sets it."""
        r, p = result, result.params
        return cls(
            request_id=r.request_id,
            model=ModelRef.of(r.model),
            image=ImageSize(width=r.width, height=r.height),
            mode=r.mode,
            health=ModalityHealth.of(r.health),
            thresholds=Thresholds.of(p, r.policy),
            camera=Camera.of(r.calibration),
            geometry_unavailable=r.geometry_unavailable,
            image_mc=ImageMC.of(r.mc),
            n_objects=len(r.objects),
            n_unsafe=r.n_unsafe,
            pick_order=r.pick_order,
            objects=[SegmentObject.of(o, _to_robot(r)) for o in r.objects],
            unimodal=(
                {m: Detection.all_of(d) for m, d in r.unimodal.items()}
                if p.include_unimodal
                else None
            ),
            timings_ms=timings_ms(r.timings, total_s) if total_s is not None else {},
        )


def _to_robot(r: SegmentResult) -> np.ndarray | None:
    return r.calibration.camera_to_robot if r.calibration is not None else None


class ServedModelRef(ModelRef):
    sha256: str  # of the model file

    @classmethod
    def of_served(cls, served: ServedModel) -> Self:
        return cls(**ModelRef.of(served.info).model_dump(), sha256=served.sha256)


class ReloadResponse(BaseModel):
    """The body of ``POST /v1/model/reload``."""

    model: ServedModelRef  # serving now
    previous: ServedModelRef | None  # served before (null: no model had loaded)
    load_s: float  # the new model's load, checks and warm-up

    @classmethod
    def of(cls, new: ServedModel, old: ServedModel | None) -> Self:
        return cls(
            model=ServedModelRef.of_served(new),
            previous=ServedModelRef.of_served(old) if old is not None else None,
            load_s=round(new.load_s, 3),
        )


class ModelResponse(BaseModel):
    name: str
    version: str
    variant: str
    precision: str
    sha256: str  # of the file loaded; a reload changes it
    path: str
    input_height: int
    input_width: int
    mask_size: int
    inputs: dict[str, list[int | str | None]]
    outputs: dict[str, list[int | str | None]]
    # What the service preprocesses uploads with: the model's, from its ONNX metadata.
    preprocessing: dict[str, Any]
    thresholds: Thresholds
    ready: bool
    # From the model card (checked against the file when it was loaded): mask AP per split and
    # condition, and what the pick risk's operating point flags; null without a card.
    card: dict[str, Any] | None = None

    @classmethod
    def of(cls, served: ServedModel, s: Settings, ready: bool) -> Self:
        """What is loaded, the default thresholds in force and the card's figures."""
        info = served.info
        defaults = SegmentParams.defaults(s, info.score_threshold)
        return cls(
            name=info.name,
            version=info.version,
            variant=info.variant,
            precision=info.precision,
            sha256=served.sha256,
            path=info.path,
            input_height=info.input_height,
            input_width=info.input_width,
            mask_size=info.mask_size,
            inputs=info.inputs,
            outputs=info.outputs,
            preprocessing=info.preprocessing.to_dict(),
            thresholds=Thresholds.of(defaults, pick_policy(defaults, s, served.risk)),
            ready=ready,
            card=card_summary(served.card),
        )


# --- the dashboard's request window (docs/api.md: stable shapes, fields only added) ---------


class RequestSummary(BaseModel):
    id: str
    time: str  # ISO 8601, UTC, milliseconds
    timestamp: float
    endpoint: str
    mode: Condition
    image: ImageSize
    # With S_m per modality (added fields): the dashboard's per-camera trend needs them for
    # every request, not only the one opened.
    image_mc: ImageMC | None
    n_objects: int
    n_unsafe: int
    health: dict[Modality, HealthSummary]
    latency_ms: float

    @classmethod
    def fields_of(cls, e: WindowEntry) -> dict[str, Any]:
        """The summary fields of ``e`` (shared with the detail view)."""
        r = e.result
        return {
            "id": r.request_id,
            "time": datetime.fromtimestamp(e.timestamp, UTC)
            .isoformat(timespec="milliseconds")
            .replace("+00:00", "Z"),
            "timestamp": round(e.timestamp, 3),
            "endpoint": e.endpoint,
            "mode": r.mode,
            "image": ImageSize(width=r.width, height=r.height),
            "image_mc": ImageMC.of(r.mc),
            "n_objects": len(r.objects),
            "n_unsafe": r.n_unsafe,
            "health": {
                m: HealthSummary(status=h.status, reason=h.reason) for m, h in r.health.items()
            },
            "latency_ms": round(e.latency_s * 1000, 1),
        }

    @classmethod
    def from_entry(cls, e: WindowEntry) -> Self:
        return cls(**cls.fields_of(e))


class RequestList(BaseModel):
    window_size: int
    count: int
    requests: list[RequestSummary]


class RequestObject(BaseModel):
    id: int
    score: float
    box: list[float]
    area: int
    mc: ObjectMC | None
    risk: float | None
    pick_safe: bool
    reasons: list[str]
    verdict: Verdict
    geometry: ObjectGeometry | None


class RequestDetail(RequestSummary):
    image_mc: ImageMC | None
    health: dict[Modality, ModalityHealth]
    model: ModelRef
    thresholds: PickThresholds
    timings_ms: dict[str, float]
    camera: Camera | None
    geometry_unavailable: str | None
    pick_order: list[int]
    objects: list[RequestObject]  # masks are not repeated: see the overlay
    gate_weights: list[list[list[float]]] | None  # [2][h][w], 3 decimals

    @classmethod
    def from_entry(cls, e: WindowEntry) -> Self:
        r = e.result
        return cls(
            **{
                **cls.fields_of(e),
                "image_mc": ImageMC.of(r.mc),
                "health": ModalityHealth.of(r.health),
            },
            model=ModelRef.of(r.model),
            thresholds=PickThresholds.of(r.params, r.policy),
            timings_ms=timings_ms(r.timings, e.latency_s),
            camera=Camera.of(r.calibration),
            geometry_unavailable=r.geometry_unavailable,
            pick_order=r.pick_order,
            objects=[
                RequestObject(
                    id=o.id,
                    score=round(o.score, 4),
                    box=o.box,
                    area=o.area,
                    mc=ObjectMC.of(o.mc),
                    risk=o.risk,
                    pick_safe=o.pick_safe,
                    reasons=o.reasons,
                    verdict=o.verdict,
                    geometry=ObjectGeometry.of(o.geometry, _to_robot(r)),
                )
                for o in r.objects
            ],
            gate_weights=(r.gate_weights.round(3).tolist() if r.gate_weights is not None else None),
        )
