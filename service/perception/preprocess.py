"""Input normalisation, written once for training, evaluation and serving.

RGB gets the standard mean/variance normalisation. Depth follows the paper
(Experiments, 4.1): invalid pixels are inpainted (Navier-Stokes), then the map is
min-max normalised per scene and flipped so the background is 0 and the nearest
point is 1.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

RGB_MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
RGB_STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)


class DepthUnusableError(ValueError):
    """A depth map with too few valid pixels to normalise into anything but noise."""

    def __init__(self, invalid_fraction: float, max_invalid_fraction: float) -> None:
        super().__init__(
            f"{invalid_fraction:.1%} of depth pixels are invalid (limit {max_invalid_fraction:.0%})"
        )
        self.invalid_fraction = invalid_fraction


@dataclass(frozen=True)
class DepthRange:
    """Depths outside [min_m, max_m] metres are treated as invalid sensor readings."""

    min_m: float = 0.05
    max_m: float = 5.0


@dataclass(frozen=True)
class PreprocessedDepth:
    normalized: np.ndarray  # float32 [H, W] in [0, 1]; background 0, nearest point 1
    invalid: np.ndarray  # bool [H, W]: pixels that were inpainted
    invalid_fraction: float


def normalize_rgb(rgb: np.ndarray) -> np.ndarray:
    """uint8 [H, W, 3] RGB -> float32 [3, H, W], mean/std normalised."""
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"expected uint8 [H, W, 3] RGB, got {rgb.dtype} {rgb.shape}")
    x = (rgb.astype(np.float32) / 255.0 - RGB_MEAN) / RGB_STD
    return np.ascontiguousarray(x.transpose(2, 0, 1))


def invalid_depth_mask(depth_m: np.ndarray, depth_range: DepthRange = DepthRange()) -> np.ndarray:
    """True where the sensor gave no usable reading: 0, NaN, inf or out of range."""
    with np.errstate(invalid="ignore"):
        return ~np.isfinite(depth_m) | (depth_m < depth_range.min_m) | (depth_m > depth_range.max_m)


def preprocess_depth(
    depth_m: np.ndarray,
    depth_range: DepthRange = DepthRange(),
    max_invalid_fraction: float = 0.9,
    inpaint_radius: int = 3,
) -> PreprocessedDepth:
    """Metric depth float [H, W] -> inpainted, min-max normalised, flipped depth.

    Raises DepthUnusableError when more than ``max_invalid_fraction`` of pixels are invalid.
    """
    if depth_m.ndim != 2:
        raise ValueError(f"expected a [H, W] depth map, got shape {depth_m.shape}")
    depth = depth_m.astype(np.float32, copy=False)
    invalid = invalid_depth_mask(depth, depth_range)
    invalid_fraction = float(invalid.mean())
    if invalid_fraction > max_invalid_fraction:
        raise DepthUnusableError(invalid_fraction, max_invalid_fraction)

    valid_values = depth[~invalid]
    near, far = float(valid_values.min()), float(valid_values.max())
    span = max(far - near, 1e-6)
    # Flip while normalising: far (background) -> 0, nearest -> 1.
    normalized = np.where(invalid, 0.0, (far - depth) / span).astype(np.float32)
    if invalid.any():
        # cv2.inpaint takes 8-bit or 32-bit float single-channel images.
        normalized = cv2.inpaint(
            normalized, invalid.astype(np.uint8), inpaint_radius, cv2.INPAINT_NS
        )
    np.clip(normalized, 0.0, 1.0, out=normalized)
    return PreprocessedDepth(normalized, invalid, invalid_fraction)


def depth_png_to_metres(depth_mm: np.ndarray, unit_m: float = 0.001) -> np.ndarray:
    """uint16 depth in sensor units (0 = invalid) -> float32 metres with NaN for invalid."""
    depth = depth_mm.astype(np.float32) * unit_m
    depth[depth_mm == 0] = np.nan
    return depth
