"""What the registered depth says about a detected mask: evidence for the pick-risk model.

A mask that follows one object has valid depth, a compact depth range, and depth steps along
its outline (the object stands out from what lies around it) rather than inside it. A mask
that covers half an object, or two objects, or a shadow, breaks one of these. Measured on each
object's mask sampled on its grid (``geometry.grid_step``, at most 48 samples a side, the grid
the 3D stage uses), so the cost does not grow with the upload's resolution. numpy and OpenCV.

On model 0.4.0 (trees fitted on val-novel, measured on test-novel) they carry most of the
risk's gain over confidence: AUROC 0.886 without them, 0.900 with them, confidence 0.872. Cost:
2.2 ms for the sample scene's 14 objects on a 2-core AMD EPYC (the masks' grid is shared with
the 3D stage, 0.7 ms more when that does not run).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

_CROSS = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))


@dataclass(frozen=True)
class DepthEvidence:
    """Per object, float64 [N] each."""

    invalid_share: np.ndarray  # share of the mask's samples without valid depth
    spread: np.ndarray  # (p90 - p10) / median of the valid depths in the mask
    outline_step: np.ndarray  # median relative depth step at the mask's outline
    inside_step: np.ndarray  # ... and inside the mask


def relative_steps(depth: np.ndarray, invalid: np.ndarray, fill: float) -> np.ndarray:
    """Depth gradient magnitude over ``fill`` (Sobel, per sample) of ``depth`` with its
    ``invalid`` samples set to ``fill``, so that a hole does not read as a step."""
    d = np.where(invalid, np.float32(fill), depth).astype(np.float32, copy=False)
    gx = cv2.Sobel(d, cv2.CV_32F, 1, 0, ksize=3, borderType=cv2.BORDER_REPLICATE)
    gy = cv2.Sobel(d, cv2.CV_32F, 0, 1, ksize=3, borderType=cv2.BORDER_REPLICATE)
    return cv2.magnitude(gx, gy) / np.float32(8.0 * fill)  # Sobel's 3x3 weights: 8 per axis


def depth_evidence(
    items: Sequence[tuple[np.ndarray, np.ndarray]], depth_min_m: float, depth_max_m: float
) -> DepthEvidence:
    """The evidence of each object ``(mask, depth)``: its mask sampled on its grid (bool
    [h, w]) and the depth at the same samples (float32 metres, NaN or out of
    ``[depth_min_m, depth_max_m]``: invalid). A mask with no valid depth gets invalid share 1
    and zeros."""
    out = np.zeros((len(items), 4))
    for k, (mask, depth) in enumerate(items):
        n = int(np.count_nonzero(mask))
        if n == 0:  # an empty window
            out[k, 0] = 1.0
            continue
        invalid = ~((depth >= depth_min_m) & (depth <= depth_max_m))  # NaN compares False
        z = depth[mask & ~invalid]
        out[k, 0] = 1.0 - len(z) / n
        if len(z) < 4:
            continue
        z.sort()
        p10, median, p90 = z[[len(z) // 10, len(z) // 2, (9 * len(z)) // 10]]
        out[k, 1] = (p90 - p10) / median
        steps = relative_steps(depth, invalid, float(median))
        # Outside the crop counts as outside the mask: a mask cut by its window has an outline.
        m8 = np.ascontiguousarray(mask).view(np.uint8)
        inner = cv2.erode(m8, _CROSS, borderValue=0).view(bool)
        for column, where in ((2, mask & ~inner & ~invalid), (3, inner & ~invalid)):
            s = steps[where]
            out[k, column] = float(np.partition(s, len(s) // 2)[len(s) // 2]) if len(s) else 0.0
    return DepthEvidence(out[:, 0], out[:, 1], out[:, 2], out[:, 3])
