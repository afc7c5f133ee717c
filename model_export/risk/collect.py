"""Per-detection evidence and labels, collected by running the service's own dataplane.

Each scene's RGB and depth files go through ``service.dataplane.segment.run_segment`` exactly as
an upload would (decode, sensor health, preprocessing, the ONNX model, paste, RLE, MC), so the
features the risk model is fitted on are the ones the service computes. A fused detection is
labelled bad when its best mask IoU with any ground-truth object is below ``GOOD_IOU``. With a
``FaultMix``, some scenes are sent under a silent sensor fault instead, re-encoded as a camera
would upload them; their ground truth is unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pycocotools import mask as mask_utils

from model_export.data.dataset import BinPickingDataset
from model_export.evaluation.metrics import GOOD_IOU
from model_export.risk.silent_faults import FaultMix, scene_bytes
from service.dataplane.model import SegmentationModel
from service.dataplane.result import SegmentParams, SegmentResult
from service.dataplane.segment import run_segment
from service.perception.masks import rle_for_pycocotools
from service.perception.risk import FEATURES
from service.settings import Settings


@dataclass(frozen=True)
class Evidence:
    """Fused detections of a split: features, labels, the image each came from, baselines."""

    features: np.ndarray  # float64 [N, len(FEATURES)]
    bad: np.ndarray  # bool [N]: best mask IoU with ground truth < GOOD_IOU
    image_ids: np.ndarray  # int [N]
    best_iou: np.ndarray  # float64 [N]
    faulted: np.ndarray  # bool [N]: the detection's scene was sent under a silent fault

    def column(self, name: str) -> np.ndarray:
        return self.features[:, FEATURES.index(name)]

    @classmethod
    def concat(cls, parts: list[Evidence]) -> Evidence:
        fields = cls.__dataclass_fields__
        return cls(*(np.concatenate([getattr(p, f) for p in parts]) for f in fields))


def best_ious(result: SegmentResult, truth: list[dict]) -> np.ndarray:
    """Best mask IoU of each fused object with any ground-truth mask (0 without truth)."""
    if not result.objects:
        return np.zeros(0)
    if not truth:
        return np.zeros(len(result.objects))
    detected = [rle_for_pycocotools(o.rle) for o in result.objects]
    gt = [rle_for_pycocotools(a["segmentation"]) for a in truth]
    iou = np.asarray(mask_utils.iou(detected, gt, [0] * len(gt)), np.float64)
    return iou.reshape(len(detected), len(gt)).max(axis=1)


def collect(
    model: SegmentationModel,
    root: Path,
    settings: Settings,
    limit: int | None = None,
    progress: bool = True,
    faults: FaultMix | None = None,
) -> Evidence:
    """Run every scene of the split at ``root`` through the dataplane; fused-mode objects only.

    ``faults`` sends a share of the scenes under a silent sensor fault instead of as stored.
    """
    from tqdm import tqdm

    dataset = BinPickingDataset(root, limit=limit)
    params = SegmentParams.defaults(settings, model.info.score_threshold)
    parts = []
    for index, image in enumerate(
        tqdm(dataset.images, desc=f"risk evidence {root.name}", disable=not progress)
    ):
        drawn = faults.draw(image["id"]) if faults is not None else None
        if drawn is None:
            rgb = (root / image["file_name"]).read_bytes()
            depth = (root / image["depth_file_name"]).read_bytes()
        else:
            fault, severity, rng = drawn
            rgb, depth = scene_bytes(fault.apply(dataset.load_raw(index), rng, severity))
        result = run_segment(
            model, settings, params, rgb, depth, request_id=f"{root.name}-{image['id']}"
        )
        if result.risk_features is None or not result.objects:
            continue  # not fused mode (a sensor check failed), or nothing detected
        iou = best_ious(result, dataset.annotations[image["id"]])
        x = result.risk_features
        n = len(x)
        parts.append(
            Evidence(x, iou < GOOD_IOU, np.full(n, image["id"]), iou, np.full(n, drawn is not None))
        )
    if not parts:
        raise ValueError(f"{root}: no fused detections to collect")
    return Evidence.concat(parts)
