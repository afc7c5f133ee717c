"""Sensor health: is an uploaded RGB frame or depth map usable as a modality at all?

A failed check makes the modality absent for the model (presence 0) and is reported with a
stable reason code plus a human-readable detail. Checks run on a strided subsample: the faults
they look for (a dead, blinded or frozen camera; a depth sensor returning nothing) cover the
whole frame, so a few tens of thousands of pixels decide it as well as all of them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np

from service.contract import Modality
from service.perception.preprocess import DepthRange, invalid_depth_mask

Status = Literal["ok", "missing", "failed"]
_SAMPLE_PIXELS = 16_384
_DEFAULT_RANGE = DepthRange()


@dataclass(frozen=True)
class HealthThresholds:
    """Limits of the checks; the service builds these from its settings."""

    rgb_dark_level: int = 16
    rgb_black_fraction: float = 0.98
    rgb_bright_level: int = 250
    rgb_saturated_fraction: float = 0.9
    rgb_constant_std: float = 2.0
    depth_max_invalid_fraction: float = 0.9
    depth_constant_range_m: float = 1e-4


@dataclass(frozen=True)
class Health:
    """Verdict on one modality. ``reason`` is None when ``status`` is ``ok``."""

    modality: Modality
    status: Status
    reason: str | None = None
    detail: str | None = None

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    @classmethod
    def missing(cls, modality: Modality) -> Health:
        return cls(modality, "missing", "missing", f"no {modality} image was uploaded")


def _subsample(a: np.ndarray) -> np.ndarray:
    h, w = a.shape[:2]
    step = max(1, round(np.sqrt(h * w / _SAMPLE_PIXELS)))
    return a[::step, ::step]


def _fraction_in(image: np.ndarray, low: int, high: int) -> float:
    """Share of pixels whose every channel lies in [low, high]."""
    # cv2.inRange, not numpy reductions over a 3-long channel axis: ~30x faster here.
    inside = cv2.inRange(image, (low,) * 3, (high,) * 3)
    return cv2.countNonZero(inside) / inside.size


def check_rgb(rgb: np.ndarray, t: HealthThresholds = HealthThresholds()) -> Health:
    """uint8 [H, W, 3] -> ok, or failed with ``rgb_black``, ``rgb_saturated``, ``rgb_constant``."""
    s = np.ascontiguousarray(_subsample(rgb))
    dark = _fraction_in(s, 0, t.rgb_dark_level)
    if dark >= t.rgb_black_fraction:
        return Health(Modality.RGB, "failed", "rgb_black", f"{dark:.1%} of pixels are black")
    bright = _fraction_in(s, t.rgb_bright_level, 255)
    if bright >= t.rgb_saturated_fraction:
        return Health(
            Modality.RGB, "failed", "rgb_saturated", f"{bright:.1%} of pixels are saturated"
        )
    std = float(cv2.meanStdDev(s)[1].max())
    if std < t.rgb_constant_std:
        return Health(
            Modality.RGB, "failed", "rgb_constant", f"frame is constant (channel std {std:.2f})"
        )
    return Health(Modality.RGB, "ok")


def check_depth(
    depth_m: np.ndarray,
    depth_range: DepthRange = _DEFAULT_RANGE,
    t: HealthThresholds = HealthThresholds(),
) -> Health:
    """float [H, W] metres -> ok, or ``depth_empty``, ``depth_mostly_invalid``, ``depth_constant``.

    Invalid pixels are 0, NaN, inf or outside ``depth_range`` (as in preprocessing).
    """
    s = _subsample(depth_m)
    invalid = invalid_depth_mask(s, depth_range)
    frac = float(invalid.mean())
    if frac >= 1.0:
        return Health(Modality.DEPTH, "failed", "depth_empty", "no valid depth pixel")
    if frac > t.depth_max_invalid_fraction:
        return Health(
            Modality.DEPTH,
            "failed",
            "depth_mostly_invalid",
            f"{frac:.1%} of depth pixels invalid (limit {t.depth_max_invalid_fraction:.0%})",
        )
    valid = s[~invalid]
    spread = float(valid.max() - valid.min())
    if spread <= t.depth_constant_range_m:
        return Health(
            Modality.DEPTH,
            "failed",
            "depth_constant",
            f"depth is constant (range {spread * 1000:.2f} mm)",
        )
    return Health(Modality.DEPTH, "ok")


def rgb_sharpness(rgb: np.ndarray) -> float:
    """How crisp an RGB frame's edges are: the mean |Laplacian| of its grey image over its
    mean gradient magnitude (uint8 [H, W, 3]; 0 for a flat frame).

    Blur weakens the second derivative faster than the first, and the ratio ignores contrast
    and brightness, so it falls when a lens defocuses or fogs while the frame stays plausible.
    Not a health check: its clean level depends on the camera and the scene, so it is watched
    against the camera's own history (``mmrnet_rgb_sharpness``, alert ``MMRNetRGBBlurred``).
    """
    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32)
    laplacian = float(np.abs(cv2.Laplacian(grey, cv2.CV_32F, ksize=3)).mean())
    gradient = float(
        cv2.magnitude(cv2.Sobel(grey, cv2.CV_32F, 1, 0), cv2.Sobel(grey, cv2.CV_32F, 0, 1)).mean()
    )
    return laplacian / gradient if gradient > 1e-6 else 0.0
