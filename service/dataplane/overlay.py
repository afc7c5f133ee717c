"""Overlay rendering, two views of one result.

``verdict`` (the default, what a cell operator looks at): every object filled translucent in
the colour of its verdict (safe green, unsafe red, degraded amber), the pick order numbered at
each pick point with the suction cup's footprint and the surface normal drawn, and a legend
with the reason each object is not picked. ``passes`` (the debug view): fused contours red,
RGB-only yellow, depth-only green (the paper's figure convention), unsafe objects filled red.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from pycocotools import mask as mask_utils

from service.contract import Modality
from service.dataplane.result import SegmentResult
from service.perception.consistency import RLE
from service.perception.masks import rle_for_pycocotools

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


def overlay_size(width: int, height: int, max_side: int | None) -> tuple[int, int]:
    """The drawn size: the upload's, scaled down so its longer side is at most ``max_side``."""
    scale = 1.0 if max_side is None else min(1.0, max_side / max(width, height))
    return max(1, round(width * scale)), max(1, round(height * scale))


def _counts(rle: RLE) -> list[int]:
    """The run lengths of a COCO RLE (zeros first): uncompressed counts as they are; the
    compressed string decoded as pycocotools' ``rleFrString`` does (5-bit groups, sign bit,
    each count after the second stored relative to the one two back)."""
    counts = rle["counts"]
    if isinstance(counts, list):
        return [int(c) for c in counts]
    text = counts.encode("ascii") if isinstance(counts, str) else bytes(counts)
    out: list[int] = []
    p, n = 0, len(text)
    while p < n:
        x, k, more = 0, 0, True
        while more:
            c = text[p] - 48
            x |= (c & 0x1F) << (5 * k)
            more = bool(c & 0x20)
            p += 1
            k += 1
            if not more and c & 0x10:
                x |= -1 << (5 * k)
        if len(out) > 2:
            x += out[-2]
        out.append(x)
    return out


def decode_box(rle: RLE, x: int, y: int, w: int, h: int) -> np.ndarray:
    """uint8 [h, w] crop of the mask at (``x``, ``y``): only the box's columns are expanded
    (the runs are column-major), so the cost follows the box, not the upload's pixels
    (``mask_utils.decode`` writes all of them: 32 ms per mask at 4096x3072)."""
    height = int(rle["size"][0])
    lo, hi = x * height, (x + w) * height
    flat = np.zeros(hi - lo, np.uint8)
    pos = 0
    for k, run in enumerate(_counts(rle)):
        end = pos + run
        if k % 2 and end > lo and pos < hi:  # a run of ones inside the columns
            flat[max(pos, lo) - lo : min(end, hi) - lo] = 1
        pos = end
        if pos >= hi:
            break
    return np.ascontiguousarray(flat.reshape(w, height)[:, y : y + h].T)


def _mask_crop(rle: RLE, sx: float, sy: float, out: tuple[int, int]) -> tuple[np.ndarray, int, int]:
    """The mask inside its box, scaled by (``sx``, ``sy``) into an ``out`` (width, height)
    picture: uint8 crop and its (x, y) offset there. Contours and fills then touch the box
    only, not the whole upload (at 4096x3072 that was most of a 6 s render)."""
    x, y, w, h = (int(v) for v in mask_utils.toBbox(rle_for_pycocotools(rle)))
    if w <= 0 or h <= 0:
        return np.zeros((0, 0), np.uint8), 0, 0
    crop = decode_box(rle, x, y, w, h)
    x0, y0 = min(int(x * sx), out[0] - 1), min(int(y * sy), out[1] - 1)
    x1 = min(max(x0 + 1, math.ceil((x + w) * sx)), out[0])
    y1 = min(max(y0 + 1, math.ceil((y + h) * sy)), out[1])
    if (x1 - x0, y1 - y0) != (w, h):
        crop = cv2.resize(crop, (x1 - x0, y1 - y0), interpolation=cv2.INTER_NEAREST)
    return crop, x0, y0


def _contours(crop: np.ndarray, x0: int, y0: int) -> list[np.ndarray]:
    if crop.size == 0:
        return []
    contours, _ = cv2.findContours(
        crop, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE, offset=(x0, y0)
    )
    return list(contours)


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
            crop, x0, y0 = _mask_crop(rle, sx, sy, (out_w, out_h))
            cv2.drawContours(img, _contours(crop, x0, y0), -1, colour, thin, cv2.LINE_AA)
    crops = [_mask_crop(rle, sx, sy, (out_w, out_h)) for rle, _, _, _ in fused]
    unsafe = np.zeros((out_h, out_w), bool)
    for (crop, x0, y0), (_, safe, _, _) in zip(crops, fused, strict=True):
        if not safe and crop.size:
            unsafe[y0 : y0 + crop.shape[0], x0 : x0 + crop.shape[1]] |= crop.astype(bool)
    if unsafe.any():
        img[unsafe] = (0.55 * img[unsafe] + 0.45 * np.array(RED)).astype(np.uint8)
    for (crop, x0, y0), (_, safe, obj_id, box) in zip(crops, fused, strict=True):
        cv2.drawContours(img, _contours(crop, x0, y0), -1, RED, 2 * thin, cv2.LINE_AA)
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
        from service.dataplane.overlay_verdict import render_verdicts  # it uses this module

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
