"""Multimodal consistency (MC) score, exactly as MMRNet section 3.2 defines it (numpy).

For a source detection set D_s and a target detection d_t, A(D_s, d_t) is the mean IoU of the
source detections that overlap d_t with IoU > 0.3; no such detection gives 0. For the fused
output D_o and the unimodal outputs D_m:

- per object k and modality m: A(D_m, d_{o,k})
- object MC: mean over modalities of A(D_m, d_{o,k})
- per-modality S_m = mIOU(D_m, D_o): mean over objects of A(D_m, d_{o,k})
- image MC S: mean over objects and modalities of A(D_m, d_{o,k})

Computed for boxes and for masks. Callers pass only the detections that take part (those above
the score threshold). The one implementation used by the service and by offline evaluation.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, TypeAlias

import numpy as np
from pycocotools import mask as mask_utils

from service.perception.masks import rle_for_pycocotools

MATCH_IOU_THRESHOLD = 0.3
"""IoUs at or below this are "non-matched" and dropped (the paper's NMS-style 30%)."""

RLE: TypeAlias = dict[str, Any]  # COCO RLE: {"size": [h, w], "counts": str | bytes}
Masks: TypeAlias = np.ndarray | Sequence[RLE]  # bool [N, H, W] or a list of N RLEs


def box_iou(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """IoU of xyxy boxes: source [S, 4], target [T, 4] -> float64 [S, T] (areas in pixels)."""
    s = np.asarray(source, dtype=np.float64).reshape(-1, 4)
    t = np.asarray(target, dtype=np.float64).reshape(-1, 4)
    area_s = np.clip(s[:, 2] - s[:, 0], 0, None) * np.clip(s[:, 3] - s[:, 1], 0, None)
    area_t = np.clip(t[:, 2] - t[:, 0], 0, None) * np.clip(t[:, 3] - t[:, 1], 0, None)
    iw = np.minimum(s[:, None, 2], t[None, :, 2]) - np.maximum(s[:, None, 0], t[None, :, 0])
    ih = np.minimum(s[:, None, 3], t[None, :, 3]) - np.maximum(s[:, None, 1], t[None, :, 1])
    inter = np.clip(iw, 0, None) * np.clip(ih, 0, None)
    union = area_s[:, None] + area_t[None, :] - inter
    with np.errstate(invalid="ignore", divide="ignore"):
        iou = np.where(union > 0, inter / union, 0.0)
    return iou


def _to_rles(masks: Masks) -> list[RLE]:
    if isinstance(masks, np.ndarray):
        if masks.ndim != 3:
            raise ValueError(f"masks must be bool [N, H, W], got shape {masks.shape}")
        if len(masks) == 0:
            return []
        return mask_utils.encode(np.asfortranarray(masks.transpose(1, 2, 0).astype(np.uint8)))
    return [rle_for_pycocotools(r) for r in masks]


def mask_iou(source: Masks, target: Masks) -> np.ndarray:
    """IoU of masks (bool [N, H, W] arrays or COCO RLE lists) -> float64 [S, T]."""
    s = _to_rles(source)
    t = _to_rles(target)
    if not s or not t:
        return np.zeros((len(s), len(t)), dtype=np.float64)
    iou = mask_utils.iou(s, t, [0] * len(t))
    return np.asarray(iou, dtype=np.float64).reshape(len(s), len(t))


def average_matched_iou(iou: np.ndarray, threshold: float = MATCH_IOU_THRESHOLD) -> np.ndarray:
    """A(D_s, d_{t,k}) for every target k, from the [S, T] IoU matrix; 0 where nothing matches."""
    iou = np.asarray(iou, dtype=np.float64)
    matched = iou > threshold
    n = matched.sum(axis=0)
    total = np.where(matched, iou, 0.0).sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, total / np.maximum(n, 1), 0.0)


def miou(iou: np.ndarray, threshold: float = MATCH_IOU_THRESHOLD) -> float | None:
    """mIOU(D_s, D_t): mean over targets of A(D_s, d_t); None when there is no target."""
    a = average_matched_iou(iou, threshold)
    return float(a.mean()) if a.size else None


@dataclass(frozen=True)
class Consistency:
    """MC scores of one kind (box or mask) for the fused objects."""

    per_modality: dict[str, np.ndarray]  # m -> A(D_m, d_{o,k}), float64 [n_o]
    object_mc: np.ndarray  # mean over modalities, float64 [n_o]
    modality_mc: dict[str, float | None]  # S_m; None without fused objects
    image_mc: float | None  # S; None without fused objects


def consistency_from_iou(
    ious: Mapping[str, np.ndarray], threshold: float = MATCH_IOU_THRESHOLD
) -> Consistency:
    """MC from each modality's [n_m, n_o] IoU matrix against the fused objects."""
    if not ious:
        raise ValueError("MC needs at least one modality")
    per = {m: average_matched_iou(iou, threshold) for m, iou in ious.items()}
    n_o = {a.shape[0] for a in per.values()}
    if len(n_o) != 1:
        raise ValueError(f"IoU matrices disagree on the number of fused objects: {n_o}")
    stacked = np.stack(list(per.values()))  # [n_modalities, n_o]
    has_objects = stacked.shape[1] > 0
    return Consistency(
        per_modality=per,
        object_mc=stacked.mean(axis=0) if has_objects else np.zeros(0),
        modality_mc={m: (float(a.mean()) if has_objects else None) for m, a in per.items()},
        image_mc=float(stacked.mean()) if has_objects else None,
    )


def box_consistency(
    fused_boxes: np.ndarray,
    unimodal_boxes: Mapping[str, np.ndarray],
    threshold: float = MATCH_IOU_THRESHOLD,
) -> Consistency:
    """Box MC of the fused boxes [n_o, 4] against each modality's boxes [n_m, 4] (xyxy)."""
    return consistency_from_iou(
        {m: box_iou(b, fused_boxes) for m, b in unimodal_boxes.items()}, threshold
    )


def mask_consistency(
    fused_masks: Masks,
    unimodal_masks: Mapping[str, Masks],
    threshold: float = MATCH_IOU_THRESHOLD,
) -> Consistency:
    """Mask MC of the fused masks against each modality's masks (bool arrays or RLE lists)."""
    fused = _to_rles(fused_masks)
    return consistency_from_iou(
        {m: mask_iou(masks, fused) for m, masks in unimodal_masks.items()}, threshold
    )


@dataclass(frozen=True)
class MCScores:
    box: Consistency
    mask: Consistency


def mc_scores(
    fused_boxes: np.ndarray,
    fused_masks: Masks,
    unimodal: Mapping[str, tuple[np.ndarray, Masks]],
    threshold: float = MATCH_IOU_THRESHOLD,
) -> MCScores:
    """Box and mask MC of the fused detections; ``unimodal`` maps m -> (boxes, masks)."""
    return MCScores(
        box=box_consistency(fused_boxes, {m: b for m, (b, _) in unimodal.items()}, threshold),
        mask=mask_consistency(fused_masks, {m: k for m, (_, k) in unimodal.items()}, threshold),
    )
