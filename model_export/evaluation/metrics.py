"""COCO AP per input condition and MC scores of a model on a split (what ``mmrnet eval``,
training's validation and the study measure).

A model is evaluated through a predictor, ``predictor(rgb, depth, presence) -> ModelOutput``
(``model_export.evaluation.predict``: eager torch or the service's ONNX runner), so this module
needs neither torch nor onnxruntime. AP is pycocotools' COCOeval, class-agnostic, x100.
Detections reach the dataset's stored size and the MC score through the service's own data plane
(``service.dataplane.postprocess``: threshold -> paste -> RLE -> MC), so what is measured here
is what the service computes.
"""

from __future__ import annotations

import contextlib
import io
from collections import defaultdict
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from typing import Any, Protocol

import numpy as np
from pycocotools import mask as mask_utils
from pycocotools.coco import COCO
from pycocotools.cocoeval import COCOeval

from model_export.common.conditions import unimodal
from model_export.data.dataset import BinPickingDataset
from service.contract import CONDITIONS, MODALITIES, Condition, Modality
from service.dataplane.postprocess import Detections, consistency, detections_at
from service.inference.session import ModelOutput
from service.perception.consistency import MCScores
from service.perception.masks import rle_for_pycocotools

GOOD_IOU = 0.5  # a fused detection is "good" if its best mask IoU with ground truth is >= this
# Every pick-safety operating point (the pick risk's, the MC threshold's) is chosen on the shifted
# validation split by one rule: flag at least this share of its bad detections, then as few good
# ones as possible. One rule, so the two policies are compared at the same catch.
CATCH = 0.9
SHIFTED_VAL = "val-novel"  # other cameras, containers, light and objects than training's
ALL_DETECTIONS = 0.0  # AP takes every detection the model returns


class Predictor(Protocol):
    def __call__(self, rgb: np.ndarray, depth: np.ndarray, presence: np.ndarray) -> ModelOutput:
        """rgb [3, H, W], depth [1, H, W] at the model size, presence [2] -> every pass."""
        ...


def presence_of(condition: Condition) -> np.ndarray:
    """The model's ``presence`` input for ``condition``, float32 [2]."""
    return np.asarray(condition.presence, np.float32)


@dataclass
class APScores:
    """COCO AP@[.5:.95] and AP50 (x100), boxes and masks."""

    box_ap: float = 0.0
    box_ap50: float = 0.0
    mask_ap: float = 0.0
    mask_ap50: float = 0.0


@dataclass
class MCBlock:
    """Mean object MC (box, mask; combined and per modality) over some fused detections."""

    objects: int = 0
    box: float | None = None
    mask: float | None = None
    mask_rgb: float | None = None
    mask_depth: float | None = None
    box_rgb: float | None = None
    box_depth: float | None = None


@dataclass
class MCSummary(MCBlock):
    """Object MC over every fused detection, image MC (mean over images), MC per material."""

    image_box: float | None = None
    image_mask: float | None = None
    by_material: dict[str, MCBlock] = field(default_factory=dict)


@dataclass
class FrameGuard:
    """How a pick-risk model's frame guard treats a split: the frames with fused detections,
    and the share of them whose image mask MC is below its threshold (every pick blocked)."""

    image_mc_threshold: float
    frames: int
    guarded: float | None

    @classmethod
    def measure(cls, image_mc_threshold: float, image_mask_mc: list[float]) -> FrameGuard:
        values = np.asarray(image_mask_mc, float)
        guarded = round(float((values < image_mc_threshold).mean()), 4) if len(values) else None
        return cls(image_mc_threshold, len(values), guarded)


@dataclass
class SplitSummary:
    """What one split measured: AP per condition, the MC summary and, given a pick-risk
    model's threshold, its frame guard."""

    num_scenes: int
    ap: dict[Condition, APScores]
    mc: MCSummary
    frame_guard: FrameGuard | None = None


@dataclass
class DetectionRecord:
    """One fused detection above the score threshold: its MC and its match to ground truth."""

    image_id: int
    score: float
    mc_box: float
    mc_mask: float
    mc_mask_rgb: float
    mc_mask_depth: float
    mc_box_rgb: float
    mc_box_depth: float
    gt_iou: float
    material: str | None  # the matched object's tag, if matched (IoU >= GOOD_IOU)

    @property
    def bad(self) -> bool:
        return self.gt_iou < GOOD_IOU


@dataclass
class SplitEvaluation:
    """Everything measured on one split: the summary and the per-detection records."""

    name: str
    summary: SplitSummary
    detections: list[DetectionRecord]


@dataclass
class EvalReport:
    """``eval.json``, and a model card's ``evaluation``."""

    model: str
    model_sha256: str | None
    command: str
    score_threshold: float
    splits: dict[str, SplitSummary]


def coco_results(image_id: int, detections: Detections) -> list[dict[str, Any]]:
    """Detections at the stored image size -> COCO result dicts."""
    out = []
    for box, score, rle in zip(detections.boxes, detections.scores, detections.rles, strict=True):
        x0, y0, x1, y1 = (float(v) for v in box)
        out.append(
            {
                "image_id": image_id,
                "category_id": 1,
                "bbox": [x0, y0, x1 - x0, y1 - y0],
                "score": float(score),
                "segmentation": rle,
            }
        )
    return out


def ground_truth(dataset: BinPickingDataset) -> COCO:
    """A pycocotools COCO of the dataset's (possibly limited) images."""
    ids = {im["id"] for im in dataset.images}
    gt = COCO()
    gt.dataset = {
        "images": dataset.images,
        "annotations": [a for a in dataset.coco["annotations"] if a["image_id"] in ids],
        "categories": dataset.coco["categories"],
    }
    with contextlib.redirect_stdout(io.StringIO()):
        gt.createIndex()
    return gt


def coco_ap(dataset: BinPickingDataset, results: list[dict[str, Any]]) -> APScores:
    if not results:
        return APScores()
    gt = ground_truth(dataset)
    out = {}
    with contextlib.redirect_stdout(io.StringIO()):
        dt = gt.loadRes(results)
        for iou_type, key in (("bbox", "box"), ("segm", "mask")):
            ev = COCOeval(gt, dt, iou_type)
            ev.params.imgIds = [im["id"] for im in dataset.images]
            ev.evaluate()
            ev.accumulate()
            ev.summarize()
            out[f"{key}_ap"] = round(100 * float(ev.stats[0]), 2)
            out[f"{key}_ap50"] = round(100 * float(ev.stats[1]), 2)
    return APScores(**out)


def evaluate_ap(predictor: Predictor, dataset: BinPickingDataset, condition: Condition) -> APScores:
    """COCO AP of the fused pass under one condition, at the dataset's stored size."""
    results = []
    for index in range(len(dataset)):
        sample = dataset[index]
        # Depth the service would refuse is absent here too (``Sample.presence``).
        prediction = predictor(sample.rgb, sample.depth, sample.presence(condition))
        letterbox = dataset.letterbox(index)
        fused = detections_at(prediction.passes[Condition.FUSED], ALL_DETECTIONS, letterbox)
        results.extend(coco_results(sample.image_id, fused))
    return coco_ap(dataset, results)


def evaluate_split(
    predictor: Predictor,
    dataset: BinPickingDataset,
    name: str,
    score_threshold: float,
    progress: bool = True,
    image_mc_threshold: float | None = None,
) -> SplitEvaluation:
    """AP under every condition and MC scores of the fused detections, in one pass over a split.

    With both inputs present, a unimodal pass *is* the fused pass under that condition (same
    graph, same presence), so one call per scene gives all three conditions. Detections below
    ``score_threshold`` take no part in MC, as in the service; AP uses all detections the
    model returns. ``image_mc_threshold`` (a pick-risk model's frame guard) adds the share of
    frames the guard would stop.
    """
    from tqdm import tqdm

    results: dict[Condition, list[dict[str, Any]]] = {c: [] for c in CONDITIONS}
    records: list[DetectionRecord] = []
    image_mc: dict[str, list[float]] = {"box": [], "mask": []}
    gt_by_image: dict[int, list[dict]] = defaultdict(list)
    for ann in dataset.coco["annotations"]:
        gt_by_image[ann["image_id"]].append(ann)
    for index in tqdm(range(len(dataset)), desc=f"eval {name}", disable=not progress):
        sample = dataset[index]
        # Depth the service would refuse is absent, as served: the "fused" pass is then RGB only.
        prediction = predictor(sample.rgb, sample.depth, sample.presence(Condition.FUSED))
        letterbox = dataset.letterbox(index)
        for condition in CONDITIONS:
            every = detections_at(prediction.passes[condition], ALL_DETECTIONS, letterbox)
            results[condition].extend(coco_results(sample.image_id, every))
        kept = {
            c: detections_at(p, score_threshold, letterbox) for c, p in prediction.passes.items()
        }
        fused = kept[Condition.FUSED]
        scores = consistency(fused, {m: kept[unimodal(m)] for m in MODALITIES})
        for kind in ("box", "mask"):
            value = getattr(scores, kind).image_mc
            if value is not None:
                image_mc[kind].append(value)
        records += _records(sample.image_id, fused, scores, gt_by_image[sample.image_id])
    ap = {c: coco_ap(dataset, results[c]) for c in CONDITIONS}
    guard = (
        None
        if image_mc_threshold is None
        else FrameGuard.measure(image_mc_threshold, image_mc["mask"])
    )
    summary = SplitSummary(len(dataset), ap, summarize_mc(records, image_mc), guard)
    return SplitEvaluation(name, summary, records)


def _records(
    image_id: int, fused: Detections, mc: MCScores, gts: list[dict]
) -> list[DetectionRecord]:
    """The fused detections of one image with their MC and best ground-truth match."""
    gt_rles = [rle_for_pycocotools(a["segmentation"]) for a in gts]
    fused_rles = [rle_for_pycocotools(r) for r in fused.rles]
    if fused_rles and gt_rles:
        iou_gt = np.asarray(mask_utils.iou(fused_rles, gt_rles, [0] * len(gt_rles)))
        iou_gt = iou_gt.reshape(len(fused_rles), len(gt_rles))
    else:
        iou_gt = np.zeros((len(fused_rles), len(gt_rles)))
    out = []
    for k in range(len(fused_rles)):
        best = int(iou_gt[k].argmax()) if gt_rles else -1
        best_iou = float(iou_gt[k, best]) if gt_rles else 0.0
        per_box, per_mask = mc.box.per_modality, mc.mask.per_modality
        out.append(
            DetectionRecord(
                image_id=image_id,
                score=float(fused.scores[k]),
                mc_box=float(mc.box.object_mc[k]),
                mc_mask=float(mc.mask.object_mc[k]),
                mc_mask_rgb=float(per_mask[Modality.RGB][k]),
                mc_mask_depth=float(per_mask[Modality.DEPTH][k]),
                mc_box_rgb=float(per_box[Modality.RGB][k]),
                mc_box_depth=float(per_box[Modality.DEPTH][k]),
                gt_iou=best_iou,
                material=gts[best].get("material", "plain") if best_iou >= GOOD_IOU else None,
            )
        )
    return out


def _mean(values: list[float]) -> float | None:
    return round(float(np.mean(values)), 4) if values else None


def mc_block(records: list[DetectionRecord]) -> MCBlock:
    return MCBlock(
        objects=len(records),
        box=_mean([r.mc_box for r in records]),
        mask=_mean([r.mc_mask for r in records]),
        mask_rgb=_mean([r.mc_mask_rgb for r in records]),
        mask_depth=_mean([r.mc_mask_depth for r in records]),
        box_rgb=_mean([r.mc_box_rgb for r in records]),
        box_depth=_mean([r.mc_box_depth for r in records]),
    )


def summarize_mc(records: list[DetectionRecord], image_mc: Mapping[str, list[float]]) -> MCSummary:
    """Image-level MC (mean over images), object MC per modality and per material tag."""
    by_material: dict[str, list[DetectionRecord]] = defaultdict(list)
    for r in records:
        if r.material is not None:
            by_material[r.material].append(r)
    return MCSummary(
        **asdict(mc_block(records)),
        image_box=_mean(image_mc["box"]),
        image_mask=_mean(image_mc["mask"]),
        by_material={m: mc_block(rs) for m, rs in sorted(by_material.items())},
    )
