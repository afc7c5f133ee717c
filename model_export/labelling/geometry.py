"""Masks to COCO polygons for the drafts, and any COCO ``segmentation`` back to a mask.

Polygons are traced on the mask upsampled ``TRACE_SCALE`` times: a contour through pixel
centres at the original resolution shrinks every object by half a pixel when pycocotools
rasterises it back (IoU 0.87 on a 20x15 box), and a labeller who accepts a draft as it is would
teach the model that shrink. At 4x the round trip is exact or within a pixel of the edge.
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np
from pycocotools import mask as mask_utils

TRACE_SCALE = 4
MIN_POLYGON_AREA = 16.0  # px; smaller pieces of a draft are specks, not worth a labeller's click
TOLERANCE = 0.5  # px; polygon simplification (fewer vertices to drag, same pixels)


def mask_to_polygons(
    mask: np.ndarray, min_area: float = MIN_POLYGON_AREA, tolerance: float = TOLERANCE
) -> list[list[float]]:
    """A binary mask [H, W] as COCO polygons ``[[x1, y1, x2, y2, ...], ...]`` (outer contours,
    each >= 3 points and >= ``min_area`` px); empty when only specks remain. Holes are filled:
    COCO polygons cannot hold them and the tools' polygon editors have none."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return []
    # Trace only the object's box (plus a margin for the contour): the upsampled full frame
    # would cost 16x its pixels per object.
    x0, y0 = int(xs.min()) - 1, int(ys.min()) - 1
    crop = np.pad(mask[y0 + 1 : ys.max() + 1, x0 + 1 : xs.max() + 1].astype(np.uint8), 1)
    k = TRACE_SCALE
    up = cv2.resize(crop, None, fx=k, fy=k, interpolation=cv2.INTER_NEAREST)
    contours, _ = cv2.findContours(up, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    polygons = []
    for contour in contours:
        if cv2.contourArea(contour) < min_area * k * k:
            continue
        points = cv2.approxPolyDP(contour, tolerance * k, True).reshape(-1, 2)
        if len(points) < 3:
            continue
        xy = (points + 0.5) / k + (x0, y0)
        polygons.append([round(float(v), 2) for v in xy.reshape(-1)])
    return polygons


def polygons_rle(polygons: list[list[float]], height: int, width: int) -> dict[str, Any]:
    """The merged RLE of ``polygons`` (pycocotools' own rasterisation: what the tools and
    COCOeval compute from them)."""
    return mask_utils.merge(mask_utils.frPyObjects(polygons, height, width))


def segmentation_mask(segmentation: list | dict, height: int, width: int) -> np.ndarray:
    """uint8 [H, W] of a COCO ``segmentation``: polygons, uncompressed RLE (``counts`` a list,
    as CVAT writes brush masks) or compressed RLE (``counts`` a string). The caller has
    checked its shape (``ingest.check_segmentation``)."""
    if isinstance(segmentation, list):
        rle = polygons_rle(segmentation, height, width)
    elif isinstance(segmentation["counts"], list):
        rle = mask_utils.frPyObjects(segmentation, height, width)
    else:
        rle = {"size": [height, width], "counts": segmentation["counts"].encode("ascii")}
    return mask_utils.decode(rle)
