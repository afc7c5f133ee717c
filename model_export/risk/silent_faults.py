"""Silent sensor faults: what a camera does wrong without tripping the service's health check.

A dead or saturated sensor is caught by ``service.perception.sensor_health`` and the service
degrades to one modality. These faults pass that check: the frame looks like a frame, but one
modality is quietly wrong. They are where MC earns its keep (the paper's argument): the fused
output keeps high confidence while the wrong modality stops agreeing with it.

Each fault maps a raw scene (uint8 RGB, depth in metres with NaN = invalid, at the stored size)
to a faulted copy, at one of three severities. Ground truth is unchanged: the objects did not
move, the camera misreported them.

The pick risk is fitted on a mix of clean and faulted frames (``FaultMix``), so it learns what a
silently wrong modality looks like; ``HELD_OUT_OF_RISK_FIT`` names the families its fit never
sees, so the fault sweep also measures it on faults it was not shown.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from model_export.data.augment import SceneArrays
from service.contract import Modality

Apply = Callable[[SceneArrays, np.random.Generator, float], SceneArrays]


@dataclass(frozen=True)
class SilentFault:
    """One fault family: the sensor it hits, what it does, and its severities."""

    name: str
    modality: Modality
    description: str  # with {s} for the severity
    severities: tuple[float, ...]
    apply: Apply
    note: str = ""  # what the sweep's figures cannot show about it (in its report)


def depth_shift(scene: SceneArrays, rng: np.random.Generator, px: float) -> SceneArrays:
    """Depth-to-RGB misregistration: the depth map is ``px`` pixels off along a random axis."""
    depth = np.full_like(scene.depth_m, np.nan)
    d = round(px)
    h, w = depth.shape
    if rng.random() < 0.5:
        depth[:, d:] = scene.depth_m[:, : w - d]
    else:
        depth[d:, :] = scene.depth_m[: h - d, :]
    return replace(scene, depth_m=depth)


def depth_scale(scene: SceneArrays, rng: np.random.Generator, factor: float) -> SceneArrays:
    """A wrong depth unit or calibration: every reading times ``factor``."""
    return replace(scene, depth_m=scene.depth_m * np.float32(factor))


def depth_flying_pixels(scene: SceneArrays, rng: np.random.Generator, share: float) -> SceneArrays:
    """Flying pixels at depth edges: ``share`` of edge pixels read a mix of fore- and background.

    Time-of-flight and stereo cameras average the two surfaces a pixel straddles.
    """
    depth = scene.depth_m.astype(np.float32, copy=True)
    filled = np.nan_to_num(depth, nan=0.0)
    near = cv2.erode(filled, np.ones((5, 5), np.uint8))
    far = cv2.dilate(filled, np.ones((5, 5), np.uint8))
    edges = (far - near) > 0.02
    pick = edges & (rng.random(depth.shape) < share)
    mix = rng.random(depth.shape).astype(np.float32)
    depth[pick] = (near * mix + far * (1 - mix))[pick]
    return replace(scene, depth_m=depth)


def depth_speckle(scene: SceneArrays, rng: np.random.Generator, share: float) -> SceneArrays:
    """Random single-pixel dropouts and outliers over ``share`` of the image."""
    depth = scene.depth_m.astype(np.float32, copy=True)
    hit = rng.random(depth.shape) < share
    outlier = hit & (rng.random(depth.shape) < 0.5)
    depth[hit & ~outlier] = np.nan
    depth[outlier] = depth[outlier] * rng.uniform(0.7, 1.3, int(outlier.sum())).astype(np.float32)
    return replace(scene, depth_m=depth)


def lens_covered(scene: SceneArrays, rng: np.random.Generator, share: float) -> SceneArrays:
    """A smudge or film over part of the colour lens: a soft dark, blurred blob at an edge."""
    h, w = scene.rgb.shape[:2]
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    corner = rng.integers(0, 4)
    cy, cx = (0.0 if corner < 2 else h), (0.0 if corner % 2 == 0 else w)
    radius = np.sqrt(share * h * w * 4 / np.pi)  # a quarter disc at the corner covers `share`
    alpha = np.clip(1.0 - (np.hypot(yy - cy, xx - cx) - radius) / (0.15 * radius + 1), 0, 1)
    blurred = cv2.GaussianBlur(scene.rgb, (0, 0), 6).astype(np.float32) * 0.35
    rgb = scene.rgb.astype(np.float32) * (1 - alpha[..., None]) + blurred * alpha[..., None]
    return replace(scene, rgb=np.clip(rgb, 0, 255).astype(np.uint8))


def rgb_blur(scene: SceneArrays, rng: np.random.Generator, sigma: float) -> SceneArrays:
    """Defocus: a Gaussian blur of ``sigma`` pixels."""
    return replace(scene, rgb=cv2.GaussianBlur(scene.rgb, (0, 0), sigma))


def rgb_glare(scene: SceneArrays, rng: np.random.Generator, count: float) -> SceneArrays:
    """``count`` saturated glare patches (light reflected off the tote or the lens)."""
    h, w = scene.rgb.shape[:2]
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    glow = np.zeros((h, w), np.float32)
    for _ in range(int(count)):
        cy, cx = rng.uniform(0, h), rng.uniform(0, w)
        sy, sx = rng.uniform(0.05, 0.12) * h, rng.uniform(0.05, 0.12) * w
        glow += np.exp(-(((yy - cy) / sy) ** 2 + ((xx - cx) / sx) ** 2))
    rgb = scene.rgb.astype(np.float32) + 255.0 * np.clip(glow * 1.5, 0, 1)[..., None]
    return replace(scene, rgb=np.clip(rgb, 0, 255).astype(np.uint8))


def rgb_colour_cast(scene: SceneArrays, rng: np.random.Generator, strength: float) -> SceneArrays:
    """A white-balance error: red up and blue down by ``strength`` (or the reverse)."""
    gains = np.array([1 + strength, 1.0, 1 - strength], np.float32)
    if rng.random() < 0.5:
        gains = gains[::-1]
    rgb = scene.rgb.astype(np.float32) * gains
    return replace(scene, rgb=np.clip(rgb, 0, 255).astype(np.uint8))


def rgb_rolling_exposure(scene: SceneArrays, rng: np.random.Generator, swing: float) -> SceneArrays:
    """Exposure that changes across the rows (flicker on a rolling shutter): gain 1 +- swing."""
    h = scene.rgb.shape[0]
    phase = rng.uniform(0, 2 * np.pi)
    gain = 1 + swing * np.sin(np.linspace(0, 3 * np.pi, h, dtype=np.float32) + phase)
    rgb = scene.rgb.astype(np.float32) * gain[:, None, None]
    return replace(scene, rgb=np.clip(rgb, 0, 255).astype(np.uint8))


SILENT_FAULTS: dict[str, SilentFault] = {
    f.name: f
    for f in (
        SilentFault(
            "depth_shift", Modality.DEPTH, "depth {s:g} px off RGB", (2, 6, 12), depth_shift
        ),
        SilentFault(
            "depth_scale",
            Modality.DEPTH,
            "depth x{s:g}",
            (0.95, 0.9, 0.8),
            depth_scale,
            note="It moves every 3D pick point along its ray by the scale error, which no "
            "mask, and so no MC, shows.",
        ),
        SilentFault(
            "depth_flying_pixels",
            Modality.DEPTH,
            "{s:.0%} of edge pixels flying",
            (0.3, 0.6, 1.0),
            depth_flying_pixels,
        ),
        SilentFault(
            "depth_speckle", Modality.DEPTH, "{s:.0%} speckle", (0.02, 0.05, 0.1), depth_speckle
        ),
        SilentFault(
            "lens_covered",
            Modality.RGB,
            "{s:.0%} of the lens covered",
            (0.1, 0.2, 0.35),
            lens_covered,
        ),
        SilentFault(
            "rgb_blur",
            Modality.RGB,
            "blur sigma {s:g} px",
            (1.0, 2.5, 4.0),
            rgb_blur,
            note="The RGB frame's edge sharpness sees it (the table's last column; metric "
            "mmrnet_rgb_sharpness, alert MMRNetRGBBlurred against the camera's own baseline).",
        ),
        SilentFault("rgb_glare", Modality.RGB, "{s:g} glare patches", (1, 3, 6), rgb_glare),
        SilentFault(
            "rgb_colour_cast",
            Modality.RGB,
            "colour cast {s:.0%}",
            (0.15, 0.3, 0.5),
            rgb_colour_cast,
        ),
        SilentFault(
            "rgb_rolling_exposure",
            Modality.RGB,
            "exposure swing +-{s:.0%} across rows",
            (0.2, 0.4, 0.6),
            rgb_rolling_exposure,
        ),
    )
}

# One family per sensor stays out of the risk's fit: the sweep's measure of faults it never saw.
HELD_OUT_OF_RISK_FIT: tuple[str, ...] = ("depth_flying_pixels", "rgb_rolling_exposure")
RISK_FIT_FAULTS: tuple[str, ...] = tuple(n for n in SILENT_FAULTS if n not in HELD_OUT_OF_RISK_FIT)


@dataclass(frozen=True)
class FaultMix:
    """``share`` of a split's scenes, each under one fault of ``families`` at one of its
    severities, drawn per scene id: the same scenes get the same faults on every run."""

    share: float
    seed: int = 0
    families: tuple[str, ...] = field(default=RISK_FIT_FAULTS)

    def __post_init__(self) -> None:
        if not 0.0 <= self.share <= 1.0:
            raise ValueError(f"fault share must be in [0, 1], got {self.share}")
        unknown = sorted(set(self.families) - set(SILENT_FAULTS))
        if unknown or not self.families:
            raise ValueError(f"unknown or no silent faults: {unknown or 'none given'}")

    def draw(self, scene_id: int) -> tuple[SilentFault, float, np.random.Generator] | None:
        """(fault, severity, the rng to apply it with) for scene ``scene_id``, or None if clean."""
        rng = np.random.default_rng((self.seed, scene_id))
        if rng.random() >= self.share:
            return None
        fault = SILENT_FAULTS[self.families[rng.integers(len(self.families))]]
        return fault, fault.severities[rng.integers(len(fault.severities))], rng


def scene_bytes(scene: SceneArrays) -> tuple[bytes, bytes]:
    """The scene as the uploads a camera would send: RGB PNG, 16-bit millimetre depth PNG."""
    ok_rgb, rgb = cv2.imencode(".png", cv2.cvtColor(scene.rgb, cv2.COLOR_RGB2BGR))
    mm = np.nan_to_num(scene.depth_m, nan=0.0, posinf=0.0, neginf=0.0) * 1000.0
    ok_depth, depth = cv2.imencode(".png", np.clip(np.rint(mm), 0, 65535).astype(np.uint16))
    if not (ok_rgb and ok_depth):
        raise ValueError("could not encode the scene as PNG")
    return rgb.tobytes(), depth.tobytes()
