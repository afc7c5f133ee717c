"""Pick risk: the calibrated probability that a fused detection is bad, from what MC measures
and what the depth shows.

A detection is *bad* when its best mask IoU with any ground-truth object is below 0.5 (a pick on
it would grasp the wrong thing or nothing). The risk model combines the evidence the service
computes for every fused object (confidence, box and mask MC per modality, how the two
unimodal passes disagree, mask area and compactness, the image border, image-level S_m, other
objects over it, and the registered depth in and along its mask) in gradient-boosted trees,
then maps their output through an isotonic calibration, so that a risk of 0.2 means about one
in five such detections is bad. It is fitted by ``mmrnet fit-risk`` (model_export/risk/) and
shipped as JSON beside the ONNX: numbers, not pickled code. The same feature function serves
fitting and serving. numpy (and pycocotools for the masks' overlaps).
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from service.perception.consistency import RLE, MCScores, box_iou, mask_iou
from service.perception.depth_evidence import DepthEvidence

FORMAT = "mmrnet-risk-2"
FEATURES: tuple[str, ...] = (
    "score",
    "mask_confidence",  # mean mask probability inside the mask
    "mask_uncertainty",  # share of the mask's support that is neither clearly in nor out
    "mc_box",
    "mc_mask",
    "mc_box_rgb",
    "mc_box_depth",
    "mc_mask_rgb",
    "mc_mask_depth",
    "mc_mask_disagreement",  # |rgb - depth|: one modality sees the object, the other does not
    "mc_box_disagreement",
    "log_area_fraction",  # mask area over image area, log10
    "compactness",  # mask area over box area
    "touches_border",  # 1 when the box reaches the image edge (a cut-off object)
    "image_mc_mask",
    "image_mc_mask_rgb",  # S_m: how well each modality agrees with the fused output overall
    "image_mc_mask_depth",
    "objects_in_image",
    # Another fused object over this one: a duplicate, or one of two halves of an object.
    "overlap_mask_iou",  # best mask IoU with another fused object
    "overlap_mask_iou_higher",  # ... with one that scored higher
    "overlap_box_iou",
    # The registered depth in and along the mask (service/perception/depth_evidence.py).
    "depth_invalid_share",
    "depth_spread",
    "depth_outline_step",
    "depth_inside_step",
)
BORDER_PX = 2.0
TREE_ARRAYS = ("feature", "threshold", "left", "right", "value")


def risk_path_beside(model_path: Path) -> Path:
    """Where a model's pick-risk model lies by default: ``<model stem>.risk.json`` beside it."""
    return model_path.with_name(f"{model_path.stem}.risk.json")


def risk_features(
    *,
    scores: np.ndarray,
    boxes: np.ndarray,
    areas: np.ndarray,
    mask_confidence: np.ndarray,
    mask_uncertainty: np.ndarray,
    rles: Sequence[RLE],
    mc: MCScores,
    depth: DepthEvidence,
    width: int,
    height: int,
) -> np.ndarray:
    """The ``FEATURES`` of every fused object, float64 [N, len(FEATURES)].

    ``boxes`` xyxy, ``areas`` (mask pixels) and ``rles`` at the upload size ``width`` x
    ``height``; the mask head's confidence and uncertainty per object; ``mc`` the MC scores of
    these objects (both modalities); ``depth`` the registered depth's evidence on their masks.
    """
    n = len(scores)
    boxes = np.asarray(boxes, np.float64).reshape(n, 4)
    box_area = np.clip(boxes[:, 2] - boxes[:, 0], 1.0, None) * np.clip(
        boxes[:, 3] - boxes[:, 1], 1.0, None
    )
    area = np.asarray(areas, np.float64)
    border = (
        (boxes[:, 0] <= BORDER_PX)
        | (boxes[:, 1] <= BORDER_PX)
        | (boxes[:, 2] >= width - BORDER_PX)
        | (boxes[:, 3] >= height - BORDER_PX)
    )
    box, mask = mc.box, mc.mask
    mask_overlap = _others(mask_iou(rles, rles))
    higher = np.asarray(scores)[None, :] > np.asarray(scores)[:, None]  # [k, j]: j above k

    def image_value(v: float | None) -> np.ndarray:
        return np.full(n, 0.0 if v is None else v)

    columns = {
        "score": np.asarray(scores, np.float64),
        "mask_confidence": np.asarray(mask_confidence, np.float64),
        "mask_uncertainty": np.asarray(mask_uncertainty, np.float64),
        "mc_box": box.object_mc,
        "mc_mask": mask.object_mc,
        "mc_box_rgb": box.per_modality["rgb"],
        "mc_box_depth": box.per_modality["depth"],
        "mc_mask_rgb": mask.per_modality["rgb"],
        "mc_mask_depth": mask.per_modality["depth"],
        "mc_mask_disagreement": np.abs(mask.per_modality["rgb"] - mask.per_modality["depth"]),
        "mc_box_disagreement": np.abs(box.per_modality["rgb"] - box.per_modality["depth"]),
        "log_area_fraction": np.log10(np.clip(area, 1.0, None) / float(width * height)),
        "compactness": np.clip(area / box_area, 0.0, 1.0),
        "touches_border": border.astype(np.float64),
        "image_mc_mask": image_value(mask.image_mc),
        "image_mc_mask_rgb": image_value(mask.modality_mc.get("rgb")),
        "image_mc_mask_depth": image_value(mask.modality_mc.get("depth")),
        "objects_in_image": np.full(n, float(n)),
        "overlap_mask_iou": mask_overlap.max(axis=1, initial=0.0),
        "overlap_mask_iou_higher": np.where(higher, mask_overlap, 0.0).max(axis=1, initial=0.0),
        "overlap_box_iou": _others(box_iou(boxes, boxes)).max(axis=1, initial=0.0),
        "depth_invalid_share": depth.invalid_share,
        "depth_spread": depth.spread,
        "depth_outline_step": depth.outline_step,
        "depth_inside_step": depth.inside_step,
    }
    if not n:
        return np.zeros((0, len(FEATURES)))
    return np.stack([np.asarray(columns[f], np.float64) for f in FEATURES], axis=1)


def _others(iou: np.ndarray) -> np.ndarray:
    """An [N, N] IoU matrix of a set with itself, each object's IoU with itself zeroed."""
    iou = np.array(iou, np.float64)
    np.fill_diagonal(iou, 0.0)
    return iou


@dataclass(frozen=True)
class Tree:
    """One regression tree in array form (sklearn's ``tree_`` layout; leaves have left = -1)."""

    feature: np.ndarray  # int [nodes]
    threshold: np.ndarray  # float [nodes]; go left when x[feature] <= threshold
    left: np.ndarray  # int [nodes]
    right: np.ndarray  # int [nodes]
    value: np.ndarray  # float [nodes]


@dataclass(frozen=True)
class Forest:
    """Every tree of an ensemble side by side ([trees, nodes], padded with leaves), walked
    together: one numpy step per tree level rather than per tree and level: 0.5 ms instead of
    4.3 ms for 17 objects and the 150 trees of the bundled risk model (one tree at a time;
    README, Intel; 0.4 ms on the AMD)."""

    feature: np.ndarray
    threshold: np.ndarray
    left: np.ndarray
    right: np.ndarray
    value: np.ndarray

    @classmethod
    def of(cls, trees: tuple[Tree, ...]) -> Forest:
        width = max(len(t.left) for t in trees)

        def stack(name: str, fill: float) -> np.ndarray:
            arrays = [getattr(t, name) for t in trees]
            return np.stack([np.pad(a, (0, width - len(a)), constant_values=fill) for a in arrays])

        return cls(
            feature=stack("feature", 0),
            threshold=stack("threshold", 0.0),
            left=stack("left", -1),
            right=stack("right", -1),
            value=stack("value", 0.0),
        )

    def predict(self, x: np.ndarray) -> np.ndarray:
        """Each tree's value for each row of ``x``, float64 [trees, rows]."""
        tree = np.arange(len(self.left))[:, None]
        rows = np.arange(len(x))[None, :]
        node = np.zeros((len(self.left), len(x)), np.int64)
        while True:
            left = self.left[tree, node]
            inner = left >= 0
            if not inner.any():
                return self.value[tree, node]
            # Leaves' features are placeholders (sklearn: -2): masked out by ``inner``.
            go_left = x[rows, self.feature[tree, node]] <= self.threshold[tree, node]
            node = np.where(inner, np.where(go_left, left, self.right[tree, node]), node)


@dataclass(frozen=True)
class RiskModel:
    """Boosted trees (log-odds) -> sigmoid -> isotonic calibration, and the operating point."""

    features: tuple[str, ...]
    init: float
    learning_rate: float
    trees: tuple[Tree, ...]
    calibration_x: np.ndarray  # increasing uncalibrated probabilities
    calibration_y: np.ndarray  # calibrated probability at each
    threshold: float  # pick_safe is false at risk >= threshold
    meta: Mapping[str, Any]
    # The frame guard: below this image mask MC, a frame is treated as silently faulty and none
    # of its objects is pick-safe (None: no guard, risk files fitted before it).
    image_mc_threshold: float | None = None
    forest: Forest | None = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        # Built at load, so a risk file that cannot be evaluated fails the start, not a request.
        object.__setattr__(self, "forest", Forest.of(self.trees) if self.trees else None)

    def raw(self, x: np.ndarray) -> np.ndarray:
        """Uncalibrated probability of "bad" per row of the feature matrix ``x``."""
        trees = self.forest.predict(x).sum(axis=0) if self.forest is not None else 0.0
        logit = self.init + self.learning_rate * trees
        return 1.0 / (1.0 + np.exp(-logit))

    def risk(self, x: np.ndarray) -> np.ndarray:
        """Calibrated probability that each detection is bad, float64 [N]."""
        if len(x) == 0:
            return np.zeros(0)
        return np.interp(self.raw(x), self.calibration_x, self.calibration_y)

    def to_json(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "features": list(self.features),
            "init": self.init,
            "learning_rate": self.learning_rate,
            "trees": [{k: getattr(t, k).tolist() for k in TREE_ARRAYS} for t in self.trees],
            "calibration": {"x": self.calibration_x.tolist(), "y": self.calibration_y.tolist()},
            "threshold": self.threshold,
            "image_mc_threshold": self.image_mc_threshold,
            "meta": dict(self.meta),
        }

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> RiskModel:
        if data.get("format") != FORMAT:
            raise ValueError(f"not a {FORMAT} risk model (format {data.get('format')!r})")
        if tuple(data["features"]) != FEATURES:
            raise ValueError(
                f"risk model features {data['features']} differ from this service's {FEATURES}"
            )
        trees = tuple(
            Tree(
                feature=np.asarray(t["feature"], np.int64),
                threshold=np.asarray(t["threshold"], np.float64),
                left=np.asarray(t["left"], np.int64),
                right=np.asarray(t["right"], np.int64),
                value=np.asarray(t["value"], np.float64),
            )
            for t in data["trees"]
        )
        return cls(
            features=tuple(data["features"]),
            init=float(data["init"]),
            learning_rate=float(data["learning_rate"]),
            trees=trees,
            calibration_x=np.asarray(data["calibration"]["x"], np.float64),
            calibration_y=np.asarray(data["calibration"]["y"], np.float64),
            threshold=float(data["threshold"]),
            meta=data.get("meta", {}),
            image_mc_threshold=(
                None
                if data.get("image_mc_threshold") is None
                else float(data["image_mc_threshold"])
            ),
        )

    @classmethod
    def load(cls, path: str | Path) -> RiskModel:
        return cls.from_json(json.loads(Path(path).read_text()))
