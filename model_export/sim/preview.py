"""Contact sheet of a generated dataset: what a person looks at before training on it.

One row per scene: RGB | colour-mapped depth (invalid pixels magenta) | RGB with instance
outlines, each outline labelled with its material.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np

INVALID_BGR = (255, 0, 255)  # magenta: not in the TURBO colour map, so holes stand out


def depth_colormap(depth_mm: np.ndarray) -> np.ndarray:
    """uint16 millimetres -> BGR image, near = red, far = blue, invalid = magenta."""
    valid = depth_mm > 0
    norm = np.zeros(depth_mm.shape, np.uint8)
    if valid.any():
        lo, hi = np.percentile(depth_mm[valid], [1, 99])
        d = (depth_mm.astype(np.float32) - lo) / max(hi - lo, 1.0)
        norm = (255 * (1.0 - np.clip(d, 0, 1))).astype(np.uint8)
    out = cv2.applyColorMap(norm, cv2.COLORMAP_TURBO)
    out[~valid] = INVALID_BGR
    return out


def _outlines(bgr: np.ndarray, anns: list[dict], rng: np.random.Generator) -> np.ndarray:
    from pycocotools import mask as mask_utils

    out = bgr.copy()
    for ann in anns:
        m = mask_utils.decode(ann["segmentation"]).astype(np.uint8)
        contours, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        colour = tuple(int(c) for c in rng.integers(64, 256, 3))
        cv2.drawContours(out, contours, -1, colour, 1, lineType=cv2.LINE_AA)
        x, y = int(ann["bbox"][0]), int(ann["bbox"][1])
        cv2.putText(
            out,
            ann["material"][:5],
            (x, max(8, y + 8)),
            cv2.FONT_HERSHEY_PLAIN,
            0.7,
            colour,
            1,
            cv2.LINE_AA,
        )
    return out


def write_preview(
    dataset_dir: str | os.PathLike[str], num_scenes: int = 4, out: str | None = None
) -> Path:
    """Write the contact sheet (default DIR/preview.png) for the first ``num_scenes`` scenes."""
    root = Path(dataset_dir)
    coco = json.loads((root / "annotations.json").read_text(encoding="utf-8"))
    by_image: dict[int, list[dict]] = {}
    for ann in coco["annotations"]:
        by_image.setdefault(ann["image_id"], []).append(ann)
    rng = np.random.default_rng(0)
    rows = []
    for img in coco["images"][:num_scenes]:
        bgr = cv2.imread(str(root / img["file_name"]), cv2.IMREAD_COLOR)
        depth = cv2.imread(str(root / img["depth_file_name"]), cv2.IMREAD_UNCHANGED)
        anns = by_image.get(img["id"], [])
        row = np.hstack([bgr, depth_colormap(depth), _outlines(bgr, anns, rng)])
        label = f"{img['file_name']}  {len(anns)} objects  invalid depth {(depth == 0).mean():.0%}"
        cv2.putText(
            row, label, (4, 12), cv2.FONT_HERSHEY_PLAIN, 0.8, (255, 255, 255), 1, cv2.LINE_AA
        )
        rows.append(row)
    sheet = np.vstack(rows)
    path = Path(out) if out else root / "preview.png"
    cv2.imwrite(str(path), sheet)
    return path
