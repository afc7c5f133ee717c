"""What both overlay views draw with: the drawn size, and each mask as a box-sized crop and its
contours, decoded from its RLE without expanding the whole upload (``overlay`` draws the
``passes`` view, ``overlay_verdict`` the ``verdict`` view)."""

from __future__ import annotations

import math

import cv2
import numpy as np
from pycocotools import mask as mask_utils

from service.perception.consistency import RLE
from service.perception.masks import rle_for_pycocotools


def overlay_size(width: int, height: int, max_side: int | None) -> tuple[int, int]:
    """The drawn size: the upload's, scaled down so its longer side is at most ``max_side``."""
    scale = 1.0 if max_side is None else min(1.0, max_side / max(width, height))
    return max(1, round(width * scale)), max(1, round(height * scale))


def rle_counts(rle: RLE) -> list[int]:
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
    for k, run in enumerate(rle_counts(rle)):
        end = pos + run
        if k % 2 and end > lo and pos < hi:  # a run of ones inside the columns
            flat[max(pos, lo) - lo : min(end, hi) - lo] = 1
        pos = end
        if pos >= hi:
            break
    return np.ascontiguousarray(flat.reshape(w, height)[:, y : y + h].T)


def mask_crop(rle: RLE, sx: float, sy: float, out: tuple[int, int]) -> tuple[np.ndarray, int, int]:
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


def mask_contours(crop: np.ndarray, x0: int, y0: int) -> list[np.ndarray]:
    if crop.size == 0:
        return []
    contours, _ = cv2.findContours(
        crop, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE, offset=(x0, y0)
    )
    return list(contours)
