"""Per modality: upload bytes -> decoded image -> sensor health -> model input.

A request's RGB and depth each go through this chain in their own thread, side by side:
OpenCV's decoders, resizes and the depth inpainting release the GIL, so the two chains overlap
on two cores. Preprocessing happens at the model's input size (depth inpainting is ~4x cheaper
at 240x320 than at 480x640): a dynamic-input model gets the upload at its own aspect ratio, its
short side at ``MMRNET_INPUT_SHORT_SIDE`` (default the model's), padded to the network's stride;
a fixed-input model gets it letterboxed (``ModelInfo.letterbox``: uniform scale, padding where
its aspect ratio differs). Either way with the model's own preprocessing parameters
(``ModelInfo.preprocessing``, from its ONNX metadata), exactly as training letterboxes and
preprocesses a stored scene (``model_export.data.dataset``).
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import TypeVar

import numpy as np

from service.contract import Modality
from service.dataplane.conditions import depth_refused
from service.dataplane.decode import decode_depth, decode_rgb, register_depth
from service.dataplane.timing import StageTimer
from service.inference.session import ModelInfo
from service.perception.letterbox import DEPTH_PAD_M, Letterbox
from service.perception.preprocess import (
    DepthUnusableError,
    PreprocessParams,
    normalize_rgb,
    preprocess_depth,
)
from service.perception.sensor_health import (
    Health,
    HealthThresholds,
    check_depth,
    check_rgb,
    rgb_sharpness,
)
from service.settings import Settings

R = TypeVar("R")
D = TypeVar("D")

# One pool thread per request running at once is all it needs (the limiter bounds those).
_RGB_POOL = ThreadPoolExecutor(max_workers=8, thread_name_prefix="mmrnet-rgb")


def health_thresholds(s: Settings, p: PreprocessParams) -> HealthThresholds:
    """The settings' sensor-health limits, with the model's own depth limit (``p``)."""
    return HealthThresholds(
        rgb_dark_level=s.rgb_dark_level,
        rgb_black_fraction=s.rgb_black_fraction,
        rgb_bright_level=s.rgb_bright_level,
        rgb_saturated_fraction=s.rgb_saturated_fraction,
        rgb_constant_std=s.rgb_constant_std,
        depth_max_invalid_fraction=p.depth_max_invalid_fraction,
        depth_constant_range_m=s.depth_constant_range_m,
    )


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
    letterbox: Letterbox | None = None  # how that size maps into the model input and back
    at_model_size: np.ndarray | None = None  # the decoded image letterboxed to the model input
    model_input: np.ndarray | None = None  # None when missing or failed
    timer: StageTimer = field(default_factory=StageTimer)
    # Depth only: the decoded map registered to the upload size (metres), for the 3D stage.
    registered: np.ndarray | None = None
    # RGB only: edge sharpness of the frame at the model size (sensor_health.rgb_sharpness).
    sharpness: float | None = None


def rgb_input(
    data: bytes | None, frame: tuple[int, int] | None, settings: Settings, model: ModelInfo
) -> ModalityInput:
    """RGB upload with header size ``frame`` -> checked frame and the input of ``model``."""
    if data is None or frame is None:
        return ModalityInput(Health.missing(Modality.RGB))
    p = model.preprocessing
    t = StageTimer()
    with t("decode"):
        rgb = decode_rgb(data, frame)
    with t("health"):
        health = check_rgb(rgb, health_thresholds(settings, p))
    with t("preprocess"):
        letterbox = model.letterbox(*frame, settings.input_short_side)
        small = letterbox.apply(rgb, p.letterbox_rgb_pad)
        model_input = normalize_rgb(small, p.rgb_mean, p.rgb_std) if health.ok else None
    # At the model size, unpadded: what the model sees. ~1 ms (240x320, one thread), in the
    # RGB chain, which runs beside the slower depth chain (bench_service: 10.5 vs 11.6 ms).
    with t("health"):
        sharpness = rgb_sharpness(letterbox.content(small)) if health.ok else None
    return ModalityInput(health, frame, letterbox, small, model_input, t, sharpness=sharpness)


def depth_input(
    data: bytes | None,
    frame: tuple[int, int] | None,
    settings: Settings,
    depth_scale: float | None,
    model: ModelInfo,
) -> ModalityInput:
    """Depth upload -> checked map and the input of ``model``, registered first to the RGB
    ``frame`` (width, height) when there is one.

    ``depth_scale``: metres per stored unit (None: the format's default). A map that passes its
    health checks but that preprocessing refuses gets the ``depth_unusable`` verdict."""
    if data is None:
        return ModalityInput(Health.missing(Modality.DEPTH))
    p = model.preprocessing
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
        health = check_depth(depth, p.depth_range, health_thresholds(settings, p))
    with t("preprocess"):
        size = (depth.shape[1], depth.shape[0])
        letterbox = model.letterbox(*size, settings.input_short_side)
        small = letterbox.apply(depth, DEPTH_PAD_M, nearest=True)
        model_input = None
        if health.ok:
            try:
                model_input = preprocess_depth(
                    small, p.depth_range, p.depth_max_invalid_fraction, region=letterbox.region
                ).normalized
            except DepthUnusableError as exc:
                health = depth_refused(str(exc))
    return ModalityInput(health, size, letterbox, small, model_input, t, depth)
