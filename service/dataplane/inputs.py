"""Per modality: upload bytes -> decoded image -> sensor health -> model input.

A request's RGB and depth each go through this chain in their own thread, side by side:
OpenCV's decoders, resizes and the depth inpainting release the GIL, so the two chains overlap
on two cores. Preprocessing happens at the model's input size (depth inpainting is ~4x cheaper
at 240x320 than at 480x640).
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import TypeVar

import cv2
import numpy as np

from service.contract import Modality
from service.dataplane.conditions import depth_refused
from service.dataplane.decode import decode_depth, decode_rgb, register_depth
from service.dataplane.timing import StageTimer
from service.perception.preprocess import (
    DepthRange,
    DepthUnusableError,
    normalize_rgb,
    preprocess_depth,
)
from service.perception.sensor_health import Health, HealthThresholds, check_depth, check_rgb
from service.settings import Settings

R = TypeVar("R")
D = TypeVar("D")

# One pool thread per request running at once is all it needs (the limiter bounds those).
_RGB_POOL = ThreadPoolExecutor(max_workers=8, thread_name_prefix="mmrnet-rgb")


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


def resize(img: np.ndarray, width: int, height: int, nearest: bool = False) -> np.ndarray:
    """``img`` at ``width`` x ``height`` (area when shrinking, linear or nearest otherwise)."""
    if img.shape[1] == width and img.shape[0] == height:
        return img
    shrink = img.shape[1] > width
    interp = cv2.INTER_NEAREST if nearest else (cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
    return cv2.resize(img, (width, height), interpolation=interp)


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
    # Depth only: the decoded map registered to the upload size (metres), for the 3D stage.
    registered: np.ndarray | None = None


def rgb_input(
    data: bytes | None, frame: tuple[int, int] | None, settings: Settings, width: int, height: int
) -> ModalityInput:
    """RGB upload with header size ``frame`` -> checked frame and model input at ``width`` x
    ``height``."""
    if data is None or frame is None:
        return ModalityInput(Health.missing(Modality.RGB))
    t = StageTimer()
    with t("decode"):
        rgb = decode_rgb(data, frame)
    with t("health"):
        health = check_rgb(rgb, health_thresholds(settings))
    with t("preprocess"):
        small = resize(rgb, width, height)
        model_input = normalize_rgb(small) if health.ok else None
    return ModalityInput(health, frame, small, model_input, t)


def depth_input(
    data: bytes | None,
    frame: tuple[int, int] | None,
    settings: Settings,
    depth_scale: float | None,
    width: int,
    height: int,
) -> ModalityInput:
    """Depth upload -> checked map and model input at ``width`` x ``height``, registered first
    to the RGB ``frame`` (width, height) when there is one.

    ``depth_scale``: metres per stored unit (None: the format's default). A map that passes its
    health checks but that preprocessing refuses gets the ``depth_unusable`` verdict."""
    if data is None:
        return ModalityInput(Health.missing(Modality.DEPTH))
    depth_range = DepthRange(settings.depth_min_m, settings.depth_max_m)
    t = StageTimer()
    with t("decode"):
        depth = decode_depth(
            data,
            settings.max_pixels,
            depth_scale,
            settings.depth_png_scale_m,
            settings.depth_nonfinite_as_invalid,
        )
        if frame is not None:
            depth = register_depth(depth, frame, settings.aspect_tolerance)
    with t("health"):
        health = check_depth(depth, depth_range, health_thresholds(settings))
    with t("preprocess"):
        small = resize(depth, width, height, nearest=True)
        model_input = None
        if health.ok:
            try:
                model_input = preprocess_depth(
                    small, depth_range, settings.depth_max_invalid_fraction
                ).normalized
            except DepthUnusableError as exc:
                health = depth_refused(str(exc))
    size = (depth.shape[1], depth.shape[0])
    return ModalityInput(health, size, small, model_input, t, depth)
