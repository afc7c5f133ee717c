"""Simulated sensor faults, applied to a raw scene before preprocessing.

Each fault takes a :class:`~model_export.data.augment.SceneArrays` (uint8 RGB, depth in metres
with NaN for invalid pixels) at the stored size and returns a faulted copy; masks and materials
are untouched, so the ground truth stays the same. Faults model what a bin-picking cell sees
when a camera fails or degrades:

- ``rgb_black``: the colour camera delivers an all-black frame (dead sensor, lens cap).
- ``rgb_saturated``: strong over-exposure, every pixel x8 (+3 stops) and clipped at 255.
- ``rgb_blurred``: defocus, a Gaussian blur with sigma = width / 80 (4 px at 320 wide).
- ``depth_zeroed``: the depth sensor returns 0 m (no return) everywhere.
- ``depth_dropout_30/60/90``: that share of the valid depth pixels is lost, in blobs
  (thresholded smooth noise, as real sensors drop out in patches).
- ``depth_noise_x3``: axial noise three times the simulator's sensor model
  (sigma = k z^2, k = 1.4e-3 m^-1, the middle of ``mmrnet sim``'s range): extra Gaussian
  noise of sigma sqrt(3^2 - 1) k z^2 on the valid pixels.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import cv2
import numpy as np

from model_export.data.augment import SceneArrays
from service.contract import Modality

SATURATION_GAIN = 8.0
BLUR_SIGMA_PER_WIDTH = 1.0 / 80.0
DROPOUT_CELL_PER_WIDTH = 1.0 / 32.0  # blob size of the dropout field (10 px at 320 wide)
SENSOR_NOISE_K = 1.4e-3  # mmrnet sim draws k in [0.8e-3, 2.0e-3]; sigma = k z^2


@dataclass(frozen=True)
class Fault:
    """One simulated fault: which sensor it hits, what it does, and the function doing it."""

    name: str
    modality: Modality  # the sensor it hits
    description: str
    apply: Callable[[SceneArrays, np.random.Generator], SceneArrays]


def rgb_black(scene: SceneArrays, rng: np.random.Generator | None = None) -> SceneArrays:
    """An all-black colour frame."""
    return replace(scene, rgb=np.zeros_like(scene.rgb))


def rgb_saturated(
    scene: SceneArrays, rng: np.random.Generator | None = None, gain: float = SATURATION_GAIN
) -> SceneArrays:
    """Over-exposure: intensities multiplied by ``gain`` and clipped at 255."""
    rgb = np.clip(scene.rgb.astype(np.float32) * gain, 0, 255).astype(np.uint8)
    return replace(scene, rgb=rgb)


def rgb_blurred(
    scene: SceneArrays,
    rng: np.random.Generator | None = None,
    sigma_per_width: float = BLUR_SIGMA_PER_WIDTH,
) -> SceneArrays:
    """Defocus: Gaussian blur with sigma proportional to the image width."""
    sigma = max(0.5, scene.rgb.shape[1] * sigma_per_width)
    return replace(scene, rgb=cv2.GaussianBlur(scene.rgb, (0, 0), sigma))


def depth_zeroed(scene: SceneArrays, rng: np.random.Generator | None = None) -> SceneArrays:
    """The depth sensor reports 0 m (no return) at every pixel."""
    return replace(scene, depth_m=np.zeros_like(scene.depth_m, dtype=np.float32))


def valid_depth(depth_m: np.ndarray) -> np.ndarray:
    """True where the raw depth holds a reading (finite and > 0)."""
    with np.errstate(invalid="ignore"):
        return np.isfinite(depth_m) & (depth_m > 0)


def depth_dropout(scene: SceneArrays, rng: np.random.Generator, fraction: float) -> SceneArrays:
    """Invalidate (NaN) ``fraction`` of the valid depth pixels, in blobs.

    A smooth random field is ranked over the valid pixels and the lowest ``fraction`` of them
    are dropped, so the share is exact and the holes are clumped.
    """
    if not 0.0 <= fraction <= 1.0:
        raise ValueError(f"dropout fraction must be in [0, 1], got {fraction}")
    depth = scene.depth_m.astype(np.float32, copy=True)
    h, w = depth.shape
    cell = max(2, round(w * DROPOUT_CELL_PER_WIDTH))
    coarse = rng.random((h // cell + 2, w // cell + 2), dtype=np.float32)
    field = cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC)
    field += rng.random((h, w), dtype=np.float32) * 1e-4  # break ties
    valid = valid_depth(depth)
    idx = np.flatnonzero(valid)
    k = round(fraction * len(idx))
    if k:
        order = np.argsort(field.ravel()[idx], kind="stable")
        depth.ravel()[idx[order[:k]]] = np.nan
    return replace(scene, depth_m=depth)


def depth_noise(
    scene: SceneArrays, rng: np.random.Generator, factor: float = 3.0, k: float = SENSOR_NOISE_K
) -> SceneArrays:
    """Axial noise ``factor`` times the sensor model's sigma = k z^2 (valid pixels only)."""
    depth = scene.depth_m.astype(np.float32, copy=True)
    valid = valid_depth(depth)
    extra = np.sqrt(max(factor**2 - 1.0, 0.0)) * k * np.square(depth[valid])
    noisy = depth[valid] + rng.standard_normal(extra.shape).astype(np.float32) * extra
    depth[valid] = np.maximum(noisy, 1e-3)
    return replace(scene, depth_m=depth)


def _dropout(fraction: float) -> Callable[[SceneArrays, np.random.Generator], SceneArrays]:
    def apply(scene: SceneArrays, rng: np.random.Generator) -> SceneArrays:
        return depth_dropout(scene, rng, fraction)

    return apply


FAULTS: dict[str, Fault] = {
    f.name: f
    for f in (
        Fault("rgb_black", Modality.RGB, "all-black colour frame", rgb_black),
        Fault("rgb_saturated", Modality.RGB, "over-exposed x8, clipped at 255", rgb_saturated),
        Fault("rgb_blurred", Modality.RGB, "defocus blur, sigma = width/80", rgb_blurred),
        Fault("depth_zeroed", Modality.DEPTH, "depth reads 0 m everywhere", depth_zeroed),
        Fault(
            "depth_dropout_30", Modality.DEPTH, "30% of valid depth lost, in blobs", _dropout(0.3)
        ),
        Fault(
            "depth_dropout_60", Modality.DEPTH, "60% of valid depth lost, in blobs", _dropout(0.6)
        ),
        Fault(
            "depth_dropout_90", Modality.DEPTH, "90% of valid depth lost, in blobs", _dropout(0.9)
        ),
        Fault(
            "depth_noise_x3", Modality.DEPTH, "axial depth noise x3 (sigma 3 k z^2)", depth_noise
        ),
    )
}


def apply_fault(scene: SceneArrays, name: str, rng: np.random.Generator) -> SceneArrays:
    """The scene with fault ``name`` applied (``"none"`` returns it unchanged)."""
    if name == "none":
        return scene
    if name not in FAULTS:
        raise KeyError(f"unknown fault {name!r}; choose from {', '.join(FAULTS)}")
    return FAULTS[name].apply(scene, rng)
