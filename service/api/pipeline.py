"""The segment pipeline: upload bytes in, scored objects out. Pure computation, no HTTP.

Runs in the inference thread pool. Preprocessing happens at the model's input size (depth
inpainting is ~4x cheaper at 240x320 than at 480x640); results are mapped back to the upload
size once, by pasting the box-frame masks directly at the upload resolution.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Literal, TypeVar

import cv2
import numpy as np

from service.api.decode import decode_depth, decode_rgb, register_depth, rgb_size
from service.api.errors import UnprocessableInputError
from service.api.rle import masks_to_rles
from service.inference.session import ModelInfo, ModelOutput, OnnxModel, PassOutput
from service.perception.consistency import MCScores, mc_scores
from service.perception.preprocess import (
    DepthRange,
    DepthUnusableError,
    normalize_rgb,
    preprocess_depth,
)
from service.perception.sensor_health import Health, HealthThresholds, check_depth, check_rgb
from service.settings import Settings

Mode = Literal["fused", "rgb_only", "depth_only"]
R = TypeVar("R")
D = TypeVar("D")
MODALITIES = ("rgb", "depth")
# Order of severity: the first reason of an object is its primary reason (metrics label).
REASON_ORDER = (
    "degraded_mode",
    "degraded_low_score",
    "mc_mask_below_threshold",
    "mc_box_below_threshold",
)


@dataclass(frozen=True)
class SegmentParams:
    """Per-request knobs, already validated (form fields over settings defaults)."""

    score_threshold: float
    mc_mask_threshold: float
    mc_box_threshold: float
    depth_scale: float | None
    include_unimodal: bool


@dataclass(frozen=True)
class Detections:
    """One pass at upload resolution, above the score threshold."""

    boxes: np.ndarray  # float32 [N, 4] xyxy upload pixels
    scores: np.ndarray  # float32 [N]
    rles: list[dict]  # COCO compressed RLE, counts as str
    areas: np.ndarray  # int64 [N] mask pixels

    def __len__(self) -> int:
        return len(self.scores)


@dataclass
class ObjectResult:
    id: int
    score: float
    box: list[float]
    area: int
    rle: dict
    mc: dict | None
    pick_safe: bool
    reasons: list[str]


@dataclass
class SegmentResult:
    request_id: str
    model: ModelInfo
    mode: Mode
    width: int
    height: int
    health: dict[str, Health]
    params: SegmentParams
    degraded_policy: str
    objects: list[ObjectResult]
    unimodal: dict[str, Detections]  # filled in fused mode
    mc: MCScores | None
    gate_weights: np.ndarray | None
    background: np.ndarray  # uint8 [h, w, 3] RGB at model size, for the overlay
    timings: dict[str, float] = field(default_factory=dict)  # seconds per stage

    @property
    def n_unsafe(self) -> int:
        return sum(not o.pick_safe for o in self.objects)

    def image_mc(self, detail: bool = False) -> dict | None:
        if self.mc is None or self.mc.box.image_mc is None:
            return None
        out: dict = {"box": self.mc.box.image_mc, "mask": self.mc.mask.image_mc}
        if detail:
            out["box_per_modality"] = self.mc.box.modality_mc
            out["mask_per_modality"] = self.mc.mask.modality_mc
        return out


class StageTimer:
    """Collects wall time per named stage (seconds)."""

    def __init__(self) -> None:
        self.times: dict[str, float] = {}

    @contextmanager
    def __call__(self, stage: str) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.times[stage] = self.times.get(stage, 0.0) + time.perf_counter() - t0

    def add_slowest(self, *timers: StageTimer) -> None:
        """Add the stages that ran side by side in ``timers``, each at its slowest time."""
        for stage in dict.fromkeys(k for timer in timers for k in timer.times):
            slowest = max(timer.times.get(stage, 0.0) for timer in timers)
            self.times[stage] = self.times.get(stage, 0.0) + slowest


def health_thresholds(s: Settings) -> HealthThresholds:
    return HealthThresholds(
        rgb_dark_level=s.rgb_dark_level,
        rgb_black_fraction=s.rgb_black_fraction,
        rgb_bright_level=s.rgb_bright_level,
        rgb_saturated_fraction=s.rgb_saturated_fraction,
        rgb_constant_std=s.rgb_constant_std,
        depth_max_invalid_fraction=s.depth_max_invalid_fraction,
        depth_constant_range_m=s.depth_constant_range_m,
    )


def _resize(img: np.ndarray, width: int, height: int, nearest: bool = False) -> np.ndarray:
    if img.shape[1] == width and img.shape[0] == height:
        return img
    shrink = img.shape[1] > width
    interp = cv2.INTER_NEAREST if nearest else (cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
    return cv2.resize(img, (width, height), interpolation=interp)


def _depth_background(depth_m: np.ndarray) -> np.ndarray:
    """A grey depth picture for the overlay when there is no RGB frame."""
    valid = np.isfinite(depth_m) & (depth_m > 0)
    out = np.zeros(depth_m.shape, np.uint8)
    if valid.any():
        near, far = float(depth_m[valid].min()), float(depth_m[valid].max())
        out[valid] = (255 * (far - depth_m[valid]) / max(far - near, 1e-6)).astype(np.uint8)
    return np.repeat(out[:, :, None], 3, axis=2)


# A request's RGB and depth are each decoded, checked and preprocessed in their own thread,
# side by side: OpenCV's decoders, resizes and the depth inpainting release the GIL, so the
# two chains overlap on two cores. One pool thread per request running at once is all it
# needs (the limiter bounds those).
_RGB_POOL = ThreadPoolExecutor(max_workers=8, thread_name_prefix="mmrnet-rgb")


def side_by_side(rgb_fn: Callable[[], R], depth_fn: Callable[[], D]) -> tuple[R, D]:
    """(rgb_fn(), depth_fn()): the RGB one on the pool, the depth one on this thread.

    An RGB error is raised before a depth error, as if they had run one after the other
    (the depth chain still runs to its end first: a few ms, on an error path only).
    """
    rgb_job = _RGB_POOL.submit(rgb_fn)
    try:
        depth_out = depth_fn()
    except Exception:
        rgb_job.result()
        raise
    return rgb_job.result(), depth_out


@dataclass
class ModalityInput:
    """One modality after decode, sensor health and preprocessing."""

    health: Health
    size: tuple[int, int] | None = None  # (width, height) uploaded (depth: registered to RGB)
    at_model_size: np.ndarray | None = None  # the decoded image resized to the model input
    model_input: np.ndarray | None = None  # None when missing or failed
    timer: StageTimer = field(default_factory=StageTimer)


def rgb_input(
    data: bytes | None, frame: tuple[int, int] | None, settings: Settings, width: int, height: int
) -> ModalityInput:
    """RGB upload with header size ``frame`` -> checked frame and model input at ``width`` x
    ``height``."""
    if data is None or frame is None:
        return ModalityInput(Health.missing("rgb"))
    t = StageTimer()
    with t("decode"):
        rgb = decode_rgb(data, frame)
    with t("health"):
        health = check_rgb(rgb, health_thresholds(settings))
    with t("preprocess"):
        small = _resize(rgb, width, height)
        model_input = normalize_rgb(small) if health.ok else None
    return ModalityInput(health, frame, small, model_input, t)


def depth_input(
    data: bytes | None,
    frame: tuple[int, int] | None,
    settings: Settings,
    params: SegmentParams,
    width: int,
    height: int,
) -> ModalityInput:
    """Depth upload -> checked map and model input at ``width`` x ``height``, registered first
    to the RGB ``frame`` (width, height) when there is one."""
    if data is None:
        return ModalityInput(Health.missing("depth"))
    depth_range = DepthRange(settings.depth_min_m, settings.depth_max_m)
    t = StageTimer()
    with t("decode"):
        depth = decode_depth(
            data,
            settings.max_pixels,
            params.depth_scale,
            settings.depth_png_scale_m,
            settings.depth_nonfinite_as_invalid,
        )
        if frame is not None:
            depth = register_depth(depth, frame, settings.aspect_tolerance)
    with t("health"):
        health = check_depth(depth, depth_range, health_thresholds(settings))
    with t("preprocess"):
        small = _resize(depth, width, height, nearest=True)
        model_input = None
        if health.ok:
            try:
                model_input = preprocess_depth(
                    small, depth_range, settings.depth_max_invalid_fraction
                ).normalized
            except DepthUnusableError as exc:
                health = Health("depth", "failed", "depth_unusable", str(exc))
    size = (depth.shape[1], depth.shape[0])
    return ModalityInput(health, size, small, model_input, t)


def to_upload(
    p: PassOutput, threshold: float, scale: tuple[float, float], width: int, height: int
) -> Detections:
    """Keep detections above ``threshold``; boxes and masks mapped to the upload size once."""
    keep = p.scores >= threshold
    sy, sx = scale
    raw_boxes = p.boxes[keep]
    boxes = (raw_boxes * np.array([sx, sy, sx, sy], np.float32)).astype(np.float32)
    np.clip(boxes[:, 0::2], 0, width, out=boxes[:, 0::2])
    np.clip(boxes[:, 1::2], 0, height, out=boxes[:, 1::2])
    rles, areas = masks_to_rles(raw_boxes, p.masks[keep], height, width, scale)
    return Detections(boxes, p.scores[keep].astype(np.float32), rles, areas)


def _mc_field(mc: MCScores, k: int) -> dict:
    return {
        "box": float(mc.box.object_mc[k]),
        "mask": float(mc.mask.object_mc[k]),
        "box_per_modality": {m: float(a[k]) for m, a in mc.box.per_modality.items()},
        "mask_per_modality": {m: float(a[k]) for m, a in mc.mask.per_modality.items()},
    }


def decide_safety(
    mode: Mode, score: float, mc: dict | None, params: SegmentParams, settings: Settings
) -> list[str]:
    """Reasons an object is not pick-safe (empty: safe)."""
    if mode != "fused" or mc is None:
        if settings.degraded_policy == "score":
            return [] if score >= settings.degraded_score_threshold else ["degraded_low_score"]
        return ["degraded_mode"]
    reasons = []
    if mc["mask"] < params.mc_mask_threshold:
        reasons.append("mc_mask_below_threshold")
    if mc["box"] < params.mc_box_threshold:
        reasons.append("mc_box_below_threshold")
    return reasons


def run_segment(
    model: OnnxModel,
    settings: Settings,
    params: SegmentParams,
    rgb_bytes: bytes | None,
    depth_bytes: bytes | None,
    request_id: str,
) -> SegmentResult:
    """Decode, check sensors, run the model's three passes, score MC and decide pick safety."""
    t = StageTimer()
    info = model.info
    h_in, w_in = info.input_height, info.input_width

    # The RGB header gives the frame depth is registered to, before either is decoded.
    with t("decode"):
        frame = rgb_size(rgb_bytes, settings.max_pixels) if rgb_bytes is not None else None
    rgb, depth = side_by_side(
        lambda: rgb_input(rgb_bytes, frame, settings, w_in, h_in),
        lambda: depth_input(depth_bytes, frame, settings, params, w_in, h_in),
    )
    t.add_slowest(rgb.timer, depth.timer)
    size = rgb.size if rgb.size is not None else depth.size
    assert size is not None  # the form parser refuses a request with neither part
    width, height = size
    health = {"rgb": rgb.health, "depth": depth.health}
    rgb_in, depth_in = rgb.model_input, depth.model_input
    with t("preprocess"):
        if rgb.at_model_size is not None:
            background = rgb.at_model_size
        else:
            assert depth.at_model_size is not None
            background = _depth_background(depth.at_model_size)

    if rgb_in is None and depth_in is None:
        reasons = "; ".join(
            f"{m}: {h.reason}" + (f" ({h.detail})" if h.detail and h.status == "failed" else "")
            for m, h in health.items()
        )
        error = UnprocessableInputError(f"no usable modality: {reasons}", code="no_usable_modality")
        error.health = health  # type: ignore[attr-defined]  # for the modality metrics
        raise error
    mode: Mode = (
        "fused"
        if rgb_in is not None and depth_in is not None
        else "rgb_only"
        if rgb_in is not None
        else "depth_only"
    )

    with t("inference"):
        out: ModelOutput = model.run(
            rgb_in, depth_in, (float(rgb_in is not None), float(depth_in is not None))
        )

    with t("postprocess"):
        scale = (height / h_in, width / w_in)
        thr = params.score_threshold
        fused = to_upload(out.passes["fused"], thr, scale, width, height)
        unimodal = (
            {m: to_upload(out.passes[m], thr, scale, width, height) for m in MODALITIES}
            if mode == "fused"
            else {}
        )

    with t("consistency"):
        mc = (
            mc_scores(fused.boxes, fused.rles, {m: (d.boxes, d.rles) for m, d in unimodal.items()})
            if mode == "fused"
            else None
        )
        objects = []
        for k in range(len(fused)):
            mc_k = _mc_field(mc, k) if mc is not None else None
            score = float(fused.scores[k])
            reasons = decide_safety(mode, score, mc_k, params, settings)
            objects.append(
                ObjectResult(
                    id=k,
                    score=score,
                    box=[round(float(v), 2) for v in fused.boxes[k]],
                    area=int(fused.areas[k]),
                    rle=fused.rles[k],
                    mc=mc_k,
                    pick_safe=not reasons,
                    reasons=reasons,
                )
            )

    return SegmentResult(
        request_id=request_id,
        model=info,
        mode=mode,
        width=width,
        height=height,
        health=health,
        params=params,
        degraded_policy=settings.degraded_policy,
        objects=objects,
        unimodal=unimodal,
        mc=mc,
        gate_weights=out.gate_weights,
        background=background,
        timings=t.times,
    )
