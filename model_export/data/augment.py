"""Training augmentation that reflects real sensors, applied before shared preprocessing."""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np


@dataclass(frozen=True)
class SceneArrays:
    """A raw scene: uint8 RGB [H, W, 3], depth in metres [H, W] (NaN = invalid), masks [K, H, W]."""

    rgb: np.ndarray
    depth_m: np.ndarray
    masks: np.ndarray
    materials: tuple[str, ...]


@dataclass
class Augmenter:
    """Camera shapes, flips, scale jitter, colour jitter on RGB, depth noise and dropout patches.

    The camera shape (``reframe``, before the scene is fitted to the model input) is drawn for
    models of dynamic input size: a crop to another aspect ratio (real RGB-D cameras are 16:9,
    16:10, nearly square as often as 4:3) and another short side, so that the model sees the
    shapes and scales it will serve.

    The colour jitter includes what differs between real cameras and lights and what the seen
    domain's light barely varies: white balance (a gain per channel) and the response curve
    (gamma). Model 0.4.1's RGB-only pass kept 0.63x of its test mask AP on test-novel, whose
    light is coloured and dimmer, against 0.78x for depth only."""

    rng: np.random.Generator
    flip_prob: float = 0.5
    scale_range: tuple[float, float] = (0.8, 1.25)
    brightness: float = 0.3
    contrast: float = 0.3
    saturation: float = 0.3
    white_balance: tuple[float, float] = (0.75, 1.25)  # gain of each channel
    gamma: tuple[float, float] = (0.75, 1.35)
    depth_noise_m: float = 0.003
    dropout_patches: tuple[int, int] = (0, 6)
    keep_aspect_prob: float = 0.4
    aspect_range: tuple[float, float] = (1.0, 16 / 9)  # width / height, drawn log-uniformly
    keep_short_side_prob: float = 0.5
    # Times the model's short side: 208-320 px for the 240 it is trained and served at.
    short_side_scale: tuple[float, float] = (0.87, 1.33)

    def reframe(self, s: SceneArrays, short_side: int) -> tuple[SceneArrays, int]:
        """A random crop of the scene to another aspect ratio, and the short side to fit it
        to: (scene, short side)."""
        if self.rng.random() >= self.keep_short_side_prob:
            short_side = round(short_side * self.rng.uniform(*self.short_side_scale))
        if self.rng.random() < self.keep_aspect_prob:
            return s, short_side
        h, w = s.rgb.shape[:2]
        aspect = float(np.exp(self.rng.uniform(*np.log(self.aspect_range))))
        ch, cw = (
            (min(h, round(w / aspect)), w) if aspect >= w / h else (h, min(w, round(h * aspect)))
        )
        y, x = (
            int(self.rng.integers(0, h - ch, endpoint=True)),
            int(self.rng.integers(0, w - cw, endpoint=True)),
        )
        rows, cols = slice(y, y + ch), slice(x, x + cw)
        return (
            replace(
                s,
                rgb=np.ascontiguousarray(s.rgb[rows, cols]),
                depth_m=np.ascontiguousarray(s.depth_m[rows, cols]),
                masks=np.ascontiguousarray(s.masks[:, rows, cols]),
            ),
            short_side,
        )

    def __call__(self, scene: SceneArrays) -> SceneArrays:
        scene = self._flip(scene)
        scene = self._scale(scene)
        return replace(scene, rgb=self._colour(scene.rgb), depth_m=self._depth(scene.depth_m))

    def _flip(self, s: SceneArrays) -> SceneArrays:
        if self.rng.random() < self.flip_prob:
            s = replace(
                s, rgb=s.rgb[:, ::-1], depth_m=s.depth_m[:, ::-1], masks=s.masks[:, :, ::-1]
            )
        if self.rng.random() < self.flip_prob:
            s = replace(s, rgb=s.rgb[::-1], depth_m=s.depth_m[::-1], masks=s.masks[:, ::-1])
        return replace(
            s,
            rgb=np.ascontiguousarray(s.rgb),
            depth_m=np.ascontiguousarray(s.depth_m),
            masks=np.ascontiguousarray(s.masks),
        )

    def _scale(self, s: SceneArrays) -> SceneArrays:
        """Zoom by a random factor about a random centre, keeping the image size."""
        h, w = s.rgb.shape[:2]
        f = float(self.rng.uniform(*self.scale_range))
        cx, cy = self.rng.uniform(0.3, 0.7) * w, self.rng.uniform(0.3, 0.7) * h
        affine = np.array([[f, 0, (1 - f) * cx], [0, f, (1 - f) * cy]], np.float32)

        def warp(a: np.ndarray, interp: int, fill: float) -> np.ndarray:
            return cv2.warpAffine(a, affine, (w, h), flags=interp, borderValue=fill)

        masks = (
            np.stack([warp(m, cv2.INTER_NEAREST, 0) for m in s.masks]) if len(s.masks) else s.masks
        )
        return replace(
            s,
            rgb=warp(s.rgb, cv2.INTER_LINEAR, 0),
            depth_m=warp(s.depth_m, cv2.INTER_NEAREST, np.nan),
            masks=masks,
        )

    def _colour(self, rgb: np.ndarray) -> np.ndarray:
        x = rgb.astype(np.float32)
        x *= self.rng.uniform(*self.white_balance, size=3).astype(np.float32)
        x *= 1 + self.rng.uniform(-self.brightness, self.brightness)
        mean = x.mean()
        x = (x - mean) * (1 + self.rng.uniform(-self.contrast, self.contrast)) + mean
        grey = x.mean(axis=2, keepdims=True)
        x = (x - grey) * (1 + self.rng.uniform(-self.saturation, self.saturation)) + grey
        x = np.clip(x, 0, 255)
        return (255 * (x / 255) ** self.rng.uniform(*self.gamma)).astype(np.uint8)

    def _depth(self, depth: np.ndarray) -> np.ndarray:
        d = depth + self.rng.normal(0, self.depth_noise_m, depth.shape).astype(np.float32)
        h, w = d.shape
        for _ in range(int(self.rng.integers(*self.dropout_patches, endpoint=True))):
            ph, pw = int(self.rng.integers(4, h // 6)), int(self.rng.integers(4, w // 6))
            y, x = int(self.rng.integers(0, h - ph)), int(self.rng.integers(0, w - pw))
            d[y : y + ph, x : x + pw] = np.nan
        return d
