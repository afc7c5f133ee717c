"""Overlay rendering, two views of one result.

``verdict`` (the default, what a cell operator looks at): every object filled translucent in
the colour of its verdict (safe green, unsafe red, degraded amber), the pick order numbered at
each pick point with the suction cup's footprint and the surface normal drawn, and a legend
with the reason each object is not picked. ``passes`` (the debug view): fused contours red,
RGB-only yellow, depth-only green (the paper's figure convention), unsafe objects filled red.
"""

from __future__ import annotations

import cv2
import numpy as np

from service.contract import Modality
from service.dataplane.overlay_masks import mask_contours, mask_crop, overlay_size
from service.dataplane.overlay_verdict import render_verdicts
from service.dataplane.result import SegmentResult
from service.perception.consistency import RLE

RED, YELLOW, GREEN, WHITE = (255, 0, 0), (255, 255, 0), (0, 255, 0), (255, 255, 255)
VIEWS = ("verdict", "passes")


def depth_background(depth_m: np.ndarray) -> np.ndarray:
    """A grey depth picture for the overlay when there is no RGB frame."""
    valid = np.isfinite(depth_m) & (depth_m > 0)
    out = np.zeros(depth_m.shape, np.uint8)
    if valid.any():
        near, far = float(depth_m[valid].min()), float(depth_m[valid].max())
        out[valid] = (255 * (far - depth_m[valid]) / max(far - near, 1e-6)).astype(np.uint8)
    return np.repeat(out[:, :, None], 3, axis=2)


def render_overlay(
    background: np.ndarray,
    width: int,
    height: int,
    fused: list[tuple[RLE, bool, int, list[float]]],
    rgb_rles: list[RLE],
    depth_rles: list[RLE],
    max_side: int | None = None,
) -> bytes:
    """PNG bytes of the overlay of a ``width`` x ``height`` upload, drawn at
    ``overlay_size(width, height, max_side)``; ``fused`` holds (rle, pick_safe, id, box)."""
    out_w, out_h = overlay_size(width, height, max_side)
    sx, sy = out_w / width, out_h / height
    img = np.ascontiguousarray(
        cv2.resize(background, (out_w, out_h), interpolation=cv2.INTER_LINEAR)
        if background.shape[:2] != (out_h, out_w)
        else background.copy()
    )
    thin = max(1, round(min(out_w, out_h) / 480))
    for rles, colour in ((rgb_rles, YELLOW), (depth_rles, GREEN)):
        for rle in rles:
            crop, x0, y0 = mask_crop(rle, sx, sy, (out_w, out_h))
            cv2.drawContours(img, mask_contours(crop, x0, y0), -1, colour, thin, cv2.LINE_AA)
    crops = [mask_crop(rle, sx, sy, (out_w, out_h)) for rle, _, _, _ in fused]
    unsafe = np.zeros((out_h, out_w), bool)
    for (crop, x0, y0), (_, safe, _, _) in zip(crops, fused, strict=True):
        if not safe and crop.size:
            unsafe[y0 : y0 + crop.shape[0], x0 : x0 + crop.shape[1]] |= crop.astype(bool)
    if unsafe.any():
        img[unsafe] = (0.55 * img[unsafe] + 0.45 * np.array(RED)).astype(np.uint8)
    for (crop, x0, y0), (_, safe, obj_id, box) in zip(crops, fused, strict=True):
        cv2.drawContours(img, mask_contours(crop, x0, y0), -1, RED, 2 * thin, cv2.LINE_AA)
        label = f"{obj_id}" if safe else f"X {obj_id}"
        org = (int(box[0] * sx), max(int(box[1] * sy) - 3, 10))
        cv2.putText(img, label, org, cv2.FONT_HERSHEY_SIMPLEX, 0.4 * thin, WHITE, thin, cv2.LINE_AA)
    ok, png = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    if not ok:  # pragma: no cover - OpenCV always encodes uint8 RGB
        raise RuntimeError("PNG encoding failed")
    return png.tobytes()


def render_result(
    result: SegmentResult, max_side: int | None = None, view: str = "verdict"
) -> bytes:
    """The overlay of a ``SegmentResult`` in ``view`` (``VIEWS``), its longer side at most
    ``max_side``."""
    if view == "verdict":
        return render_verdicts(result, max_side)
    if view != "passes":
        raise ValueError(f"unknown overlay view {view!r}; one of {VIEWS}")
    uni = result.unimodal
    return render_overlay(
        result.background,
        result.width,
        result.height,
        [(o.rle, o.pick_safe, o.id, o.box) for o in result.objects],
        uni[Modality.RGB].rles if Modality.RGB in uni else [],
        uni[Modality.DEPTH].rles if Modality.DEPTH in uni else [],
        max_side,
    )
