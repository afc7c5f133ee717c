"""Response shapes of the JSON endpoints (they also document the API in /docs)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel


class ErrorDetail(BaseModel):
    code: str
    message: str


class ErrorResponse(BaseModel):
    error: ErrorDetail


class RLE(BaseModel):
    size: list[int]  # [height, width]
    counts: str  # COCO compressed RLE


class ModalityHealth(BaseModel):
    status: Literal["ok", "missing", "failed"]
    reason: str | None = None
    detail: str | None = None


class ObjectMC(BaseModel):
    box: float
    mask: float
    box_per_modality: dict[str, float]
    mask_per_modality: dict[str, float]


class ImageMC(BaseModel):
    box: float
    mask: float
    box_per_modality: dict[str, float | None]
    mask_per_modality: dict[str, float | None]


class SegmentObject(BaseModel):
    id: int
    score: float
    box: list[float]  # xyxy, pixels of the uploaded image
    area: int  # mask pixels
    mask: RLE
    mc: ObjectMC | None  # null outside fused mode
    pick_safe: bool
    reasons: list[str]


class Detection(BaseModel):
    id: int
    score: float
    box: list[float]
    area: int
    mask: RLE


class ModelRef(BaseModel):
    name: str
    version: str
    variant: str


class ImageSize(BaseModel):
    width: int
    height: int


class Thresholds(BaseModel):
    score: float
    mc_mask: float
    mc_box: float
    degraded_policy: str
    depth_scale: float | None


class SegmentResponse(BaseModel):
    request_id: str
    model: ModelRef
    image: ImageSize
    mode: Literal["fused", "rgb_only", "depth_only"]
    health: dict[str, ModalityHealth]
    thresholds: Thresholds
    image_mc: ImageMC | None
    n_objects: int
    n_unsafe: int
    objects: list[SegmentObject]
    unimodal: dict[str, list[Detection]] | None = None  # with include_unimodal=true
    timings_ms: dict[str, float]


class ModelResponse(BaseModel):
    name: str
    version: str
    variant: str
    path: str
    input_height: int
    input_width: int
    mask_size: int
    inputs: dict[str, list[int | str | None]]
    outputs: dict[str, list[int | str | None]]
    thresholds: Thresholds
    ready: bool
