"""Overlay rendering: fused contours red, RGB-only yellow, depth-only green (the paper's figure
convention); unsafe objects get a translucent red fill and an ``X`` label."""

from __future__ import annotations

import cv2
import numpy as np

from service.contract import Modality
from service.dataplane.result import SegmentResult
from service.perception.consistency import RLE
from service.perception.masks import decode_rle

RED, YELLOW, GREEN, WHITE = (255, 0, 0), (255, 255, 0), (0, 255, 0), (255, 255, 255)


def depth_background(depth_m: np.ndarray) -> np.ndarray:
    """A grey depth picture for the overlay when there is no RGB frame."""
    valid = np.isfinite(depth_m) & (depth_m > 0)
    out = np.zeros(depth_m.shape, np.uint8)
    if valid.any():
        near, far = float(depth_m[valid].min()), float(depth_m[valid].max())
        out[valid] = (255 * (far - depth_m[valid]) / max(far - near, 1e-6)).astype(np.uint8)
    return np.repeat(out[:, :, None], 3, axis=2)


def _contours(rle: RLE) -> list[np.ndarray]:
    mask = decode_rle([rle])[0].astype(np.uint8)
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    return list(contours)


def render_overlay(
    background: np.ndarray,
    width: int,
    height: int,
    fused: list[tuple[RLE, bool, int, list[float]]],
    rgb_rles: list[RLE],
    depth_rles: list[RLE],
) -> bytes:
    """PNG bytes at ``width`` x ``height``; ``fused`` holds (rle, pick_safe, id, box)."""
    img = np.ascontiguousarray(
        cv2.resize(background, (width, height), interpolation=cv2.INTER_LINEAR)
        if background.shape[:2] != (height, width)
        else background.copy()
    )
    thin = max(1, round(min(width, height) / 480))
    for rles, colour in ((rgb_rles, YELLOW), (depth_rles, GREEN)):
        for rle in rles:
            cv2.drawContours(img, _contours(rle), -1, colour, thin, cv2.LINE_AA)
    unsafe = np.zeros((height, width), bool)
    for rle, safe, _, _ in fused:
        if not safe:
            unsafe |= decode_rle([rle])[0]
    if unsafe.any():
        img[unsafe] = (0.55 * img[unsafe] + 0.45 * np.array(RED)).astype(np.uint8)
    for rle, safe, obj_id, box in fused:
        cv2.drawContours(img, _contours(rle), -1, RED, 2 * thin, cv2.LINE_AA)
        label = f"{obj_id}" if safe else f"X {obj_id}"
        org = (int(box[0]), max(int(box[1]) - 3, 10))
        cv2.putText(img, label, org, cv2.FONT_HERSHEY_SIMPLEX, 0.4 * thin, WHITE, thin, cv2.LINE_AA)
    ok, png = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    if not ok:  # pragma: no cover - OpenCV always encodes uint8 RGB
        raise RuntimeError("PNG encoding failed")
    return png.tobytes()


def render_result(result: SegmentResult) -> bytes:
    """The overlay of a ``SegmentResult``."""
    uni = result.unimodal
    return render_overlay(
        result.background,
        result.width,
        result.height,
        [(o.rle, o.pick_safe, o.id, o.box) for o in result.objects],
        uni[Modality.RGB].rles if Modality.RGB in uni else [],
        uni[Modality.DEPTH].rles if Modality.DEPTH in uni else [],
    )
