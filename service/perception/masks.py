"""Mask geometry: pasting box-frame mask probabilities into an image, and COCO RLE."""

from __future__ import annotations

import math

import cv2
import numpy as np
from pycocotools import mask as mask_utils


def paste_window(
    box: np.ndarray, height: int, width: int, scale: tuple[float, float] = (1.0, 1.0)
) -> tuple[int, int, int, int]:
    """(x0, y0, x1, y1): the pixels of a height x width image a box's mask is pasted into
    (the scaled box, rounded outwards, clipped to the image; may be empty)."""
    sy, sx = scale
    x0 = min(max(math.floor(box[0] * sx), 0), width)
    y0 = min(max(math.floor(box[1] * sy), 0), height)
    x1 = min(max(math.ceil(box[2] * sx), x0), width)
    y1 = min(max(math.ceil(box[3] * sy), y0), height)
    return x0, y0, x1, y1


def paste_mask(
    box: np.ndarray,
    prob: np.ndarray,
    window: tuple[int, int, int, int],
    threshold: float = 0.5,
    scale: tuple[float, float] = (1.0, 1.0),
    step: int = 1,
) -> np.ndarray:
    """One [M, M] box-frame mask probability -> bool mask over ``window`` (``paste_window``),
    every ``step``-th pixel of it: the full paste's ``[::step, ::step]``, computed at the step
    (the affine map divided by ``step``: each output pixel samples where the full paste would,
    for step**2 less work; the 3D stage measures large masks on such a grid)."""
    ix0, iy0, ix1, iy1 = window
    size = (-(-(ix1 - ix0) // step), -(-(iy1 - iy0) // step))  # (w, h), rounded up
    if ix1 <= ix0 or iy1 <= iy0:
        return np.zeros(size[::-1], dtype=bool)  # paste_window: never negative
    sy, sx = scale
    x0, y0, x1, y1 = box[0] * sx, box[1] * sy, box[2] * sx, box[3] * sy
    bw, bh = max(x1 - x0, 1e-3), max(y1 - y0, 1e-3)
    m = prob.shape[0]
    # Affine map from the box-frame grid to image pixels (pixel centres), as RoIAlign samples.
    affine = (
        np.array(
            [
                [bw / m, 0, x0 - ix0 + bw / (2 * m) - 0.5],
                [0, bh / m, y0 - iy0 + bh / (2 * m) - 0.5],
            ],
            dtype=np.float64,
        )
        / step
    )
    warped = cv2.warpAffine(
        prob.astype(np.float32, copy=False),
        affine,
        size,
        flags=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=0.0,
    )
    return warped > threshold


def paste_masks(
    boxes: np.ndarray,
    masks: np.ndarray,
    height: int,
    width: int,
    threshold: float = 0.5,
    scale: tuple[float, float] = (1.0, 1.0),
) -> np.ndarray:
    """Paste [N, M, M] box-frame mask probabilities into bool [N, height, width] masks.

    ``boxes`` are xyxy in the coordinates the masks were predicted in; ``scale`` =
    (sy, sx) maps them to the output image, so masks are pasted once, directly at
    the resolution the caller needs.
    """
    out = np.zeros((len(boxes), height, width), dtype=bool)
    for i, (box, prob) in enumerate(zip(boxes, masks, strict=True)):
        window = paste_window(box, height, width, scale)
        x0, y0, x1, y1 = window
        out[i, y0:y1, x0:x1] = paste_mask(box, prob, window, threshold, scale)
    return out


def encode_rle(masks: np.ndarray) -> list[dict]:
    """bool [N, H, W] -> COCO compressed RLEs with ``counts`` as str (JSON-ready)."""
    if len(masks) == 0:
        return []
    rles = mask_utils.encode(np.asfortranarray(masks.transpose(1, 2, 0).astype(np.uint8)))
    for rle in rles:
        rle["counts"] = rle["counts"].decode("ascii")
    return rles


def rle_for_pycocotools(rle: dict) -> dict:
    """An RLE with ``counts`` as bytes, as pycocotools wants (JSON round trips give str)."""
    counts = rle["counts"]
    return {
        "size": list(rle["size"]),
        "counts": counts.encode("ascii") if isinstance(counts, str) else counts,
    }


def decode_rle(rles: list[dict]) -> np.ndarray:
    """COCO RLEs (``counts`` str or bytes) -> bool [N, H, W]."""
    if not rles:
        return np.zeros((0, 0, 0), dtype=bool)
    fixed = [rle_for_pycocotools(r) for r in rles]
    return mask_utils.decode(fixed).transpose(2, 0, 1).astype(bool)
