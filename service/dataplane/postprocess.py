"""From a model pass to detections at the upload size, and their multimodal consistency.

A pass is in model-input pixels, the upload letterboxed into it (``Letterbox``); detections
come back in the upload's pixels, the padding removed.

Both functions here are the one implementation used by the service, the evaluation and the
study's fault sweep, so the MC figures measured offline describe what the service returns.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from itertools import compress

import numpy as np

from service.contract import Modality
from service.dataplane.rle import masks_to_rles
from service.inference.session import PassOutput
from service.perception.consistency import RLE, MCScores, mc_scores
from service.perception.letterbox import Letterbox


@dataclass(frozen=True)
class Detections:
    """One pass at upload resolution, above the score threshold."""

    boxes: np.ndarray  # float32 [N, 4] xyxy upload pixels
    scores: np.ndarray  # float32 [N]
    rles: list[RLE]  # COCO compressed RLE at the upload size, counts as str
    areas: np.ndarray  # int64 [N] mask pixels
    # From the box-frame mask probabilities: the mean probability over the mask (how sure the
    # mask head is) and the share of its support that is neither clearly in nor out.
    mask_confidence: np.ndarray  # float32 [N]
    mask_uncertainty: np.ndarray  # float32 [N]
    index: np.ndarray  # int [N]: each detection's row in the pass (for ``mask_crops``)

    def __len__(self) -> int:
        return len(self.scores)


def detections_at(pass_output: PassOutput, threshold: float, letterbox: Letterbox) -> Detections:
    """The detections of one pass with score >= ``threshold``, mapped to the image of
    ``letterbox`` (``letterbox.width`` x ``letterbox.height``).

    ``pass_output`` is in model-input pixels; the letterbox's padding offset is removed and its
    ``scale`` maps the content to the image (uniformly, up to the rounding of the content to
    whole pixels). Boxes are scaled and clipped to the image; the box-frame masks are pasted
    once, directly at the image size, and encoded as COCO RLE. The one implementation used by
    the service (upload size), the evaluation and the study's fault sweep (the dataset's stored
    size).
    """
    keep, raw_boxes, boxes = kept(pass_output, threshold, letterbox)
    probs = pass_output.masks[keep]
    height, width = letterbox.height, letterbox.width
    rles, areas = masks_to_rles(raw_boxes, probs, height, width, letterbox.scale)
    # A mask that covers no pixel of the image is no object: a sliver of a box at an extreme
    # aspect ratio (an attack's 4096x1 upload returned one with area 0).
    nonempty = areas > 0
    keep, boxes, probs, areas = keep[nonempty], boxes[nonempty], probs[nonempty], areas[nonempty]
    rles = list(compress(rles, nonempty))
    confidence, uncertainty = mask_quality(probs)
    scores = pass_output.scores[keep].astype(np.float32)
    return Detections(boxes, scores, rles, areas, confidence, uncertainty, keep)


def kept(
    pass_output: PassOutput, threshold: float, letterbox: Letterbox
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Which detections of a pass may be objects, and their boxes: (indices into the pass,
    boxes relative to the letterbox's content, boxes in image pixels clipped to the image).

    Kept: score >= ``threshold`` and a box that is not empty once clipped to the image (a
    detection in the letterbox's padding is not an object). ``detections_at`` then also drops
    those whose mask covers no pixel."""
    keep = np.flatnonzero(pass_output.scores >= threshold)
    sy, sx = letterbox.scale
    raw_boxes = letterbox.to_content(pass_output.boxes[keep])
    boxes = (raw_boxes * np.array([sx, sy, sx, sy], np.float32)).astype(np.float32)
    np.clip(boxes[:, 0::2], 0, letterbox.width, out=boxes[:, 0::2])
    np.clip(boxes[:, 1::2], 0, letterbox.height, out=boxes[:, 1::2])
    inside = (boxes[:, 2] > boxes[:, 0]) & (boxes[:, 3] > boxes[:, 1])
    return keep[inside], raw_boxes[inside], boxes[inside]


def mask_quality(probs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(mean probability inside the mask, uncertain share of the support) per box-frame mask.

    Inside is p > 0.5, the support p > 0.2, uncertain 0.2 < p < 0.8; a mask with no support
    gives 0 and 1.
    """
    if len(probs) == 0:
        return np.zeros(0, np.float32), np.zeros(0, np.float32)
    probs = np.asarray(probs, np.float32).reshape(len(probs), -1)
    inside = probs > 0.5
    support = probs > 0.2
    uncertain = support & (probs < 0.8)
    n_in, n_support = inside.sum(axis=1), support.sum(axis=1)
    confidence = np.where(n_in > 0, (probs * inside).sum(axis=1) / np.maximum(n_in, 1), 0.0)
    uncertainty = np.where(n_support > 0, uncertain.sum(axis=1) / np.maximum(n_support, 1), 1.0)
    return confidence.astype(np.float32), uncertainty.astype(np.float32)


def consistency(fused: Detections, unimodal: Mapping[Modality, Detections]) -> MCScores:
    """Box and mask MC (paper, section 3.2) of the fused detections against each modality's.

    Wraps ``service.perception.consistency.mc_scores``; pass the detections that take part
    (those ``detections_at`` kept). The one implementation used by the service, the evaluation
    and the study's fault sweep.
    """
    return mc_scores(fused.boxes, fused.rles, {m: (d.boxes, d.rles) for m, d in unimodal.items()})


@dataclass(frozen=True)
class ObjectMC:
    """The MC scores of one fused object: combined and per modality, box and mask."""

    box: float
    mask: float
    box_per_modality: dict[Modality, float]
    mask_per_modality: dict[Modality, float]


def object_mc(mc: MCScores, k: int) -> ObjectMC:
    """The scores of fused object ``k``."""
    return ObjectMC(
        box=float(mc.box.object_mc[k]),
        mask=float(mc.mask.object_mc[k]),
        box_per_modality={Modality(m): float(a[k]) for m, a in mc.box.per_modality.items()},
        mask_per_modality={Modality(m): float(a[k]) for m, a in mc.mask.per_modality.items()},
    )
