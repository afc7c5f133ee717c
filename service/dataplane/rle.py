"""Masks at upload resolution straight to COCO RLE, one box-sized crop at a time.

Pasting every mask into a full [N, H, W] stack and RLE-encoding that costs ~25 ms for 50
objects at 480x640 (mostly copying zeros). Here each mask is pasted (with the shared
``paste_mask``) only into its box's pixel window and the run lengths are computed from that
crop: the rest of the image is zeros, so the runs outside the window are known.
"""

from __future__ import annotations

import numpy as np
from pycocotools import mask as mask_utils

from service.perception.consistency import RLE
from service.perception.masks import paste_mask, paste_window


def crop_to_rle(crop: np.ndarray, top: int, left: int, height: int, width: int) -> RLE:
    """COCO compressed RLE (counts str) of an HxW mask that is zero outside ``crop``."""
    ch, cw = crop.shape
    if ch == 0 or cw == 0 or not crop.any():
        runs = [height * width]
    else:
        cols = np.zeros((cw, height), dtype=bool)  # the window's columns, full height
        cols[:, top : top + ch] = crop.T
        flat = cols.ravel()  # column-major (COCO) order
        edges = np.flatnonzero(flat[1:] != flat[:-1]) + 1
        lengths = np.diff(np.concatenate(([0], edges, [flat.size]))).tolist()
        if flat[0]:
            lengths.insert(0, 0)  # RLE counts start with a run of zeros
        lengths[0] += left * height
        after = (width - left - cw) * height
        if len(lengths) % 2:  # last run is zeros: extend it
            lengths[-1] += after
        elif after:
            lengths.append(after)
        runs = lengths
    rle = mask_utils.frPyObjects({"size": [height, width], "counts": runs}, height, width)
    rle["counts"] = rle["counts"].decode("ascii")
    rle["size"] = [height, width]
    return rle


def masks_to_rles(
    boxes: np.ndarray,
    masks: np.ndarray,
    height: int,
    width: int,
    scale: tuple[float, float],
) -> tuple[list[RLE], np.ndarray]:
    """Box-frame mask probabilities (boxes in model pixels) -> RLEs at HxW and mask areas."""
    rles: list[RLE] = []
    areas = np.zeros(len(boxes), np.int64)
    for i, (box, prob) in enumerate(zip(boxes, masks, strict=True)):
        window = paste_window(box, height, width, scale)
        crop = paste_mask(box, prob, window, scale=scale)
        areas[i] = int(crop.sum())
        rles.append(crop_to_rle(crop, window[1], window[0], height, width))
    return rles, areas
