"""Reader for the project's RGB-D dataset layout (docs/contracts.md, section 1).

The same layout is how real captured data is brought in. A sample is returned
preprocessed by the shared ``service.perception.preprocess`` functions, so the
model trains on exactly what the service will feed it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from model_export.data.augment import Augmenter, SceneArrays
from service.perception.masks import decode_rle
from service.perception.preprocess import (
    DepthUnusableError,
    depth_png_to_metres,
    normalize_rgb,
    preprocess_depth,
)


@dataclass(frozen=True)
class Sample:
    """One preprocessed scene: model inputs plus targets in model-input pixels."""

    image_id: int
    rgb: np.ndarray  # float32 [3, H, W], normalised
    depth: np.ndarray  # float32 [1, H, W], preprocessed to [0, 1]
    depth_usable: bool
    boxes: np.ndarray  # float32 [K, 4] xyxy
    masks: np.ndarray  # uint8 [K, H, W]
    materials: tuple[str, ...]


class BinPickingDataset:
    """Scenes of ``root/annotations.json`` at the model input size ``(height, width)``."""

    def __init__(
        self,
        root: str | Path,
        size: tuple[int, int] | None = None,
        augmenter: Augmenter | None = None,
        limit: int | None = None,
    ) -> None:
        self.root = Path(root)
        ann_path = self.root / "annotations.json"
        if not ann_path.is_file():
            raise FileNotFoundError(f"{ann_path} not found: generate it with `mmrnet sim`")
        self.coco = json.loads(ann_path.read_text())
        self.images = sorted(self.coco["images"], key=lambda im: im["id"])[:limit]
        self.annotations: dict[int, list[dict]] = {im["id"]: [] for im in self.images}
        for ann in self.coco["annotations"]:
            if ann["image_id"] in self.annotations:
                self.annotations[ann["image_id"]].append(ann)
        first = self.images[0] if self.images else {"height": 240, "width": 320}
        self.size = size or (first["height"], first["width"])
        self.augmenter = augmenter

    def __len__(self) -> int:
        return len(self.images)

    def load_raw(self, index: int) -> SceneArrays:
        """RGB uint8 [H, W, 3], depth metres (NaN invalid), instance masks, at the stored size."""
        image = self.images[index]
        bgr = cv2.imread(str(self.root / image["file_name"]), cv2.IMREAD_COLOR)
        depth_raw = cv2.imread(str(self.root / image["depth_file_name"]), cv2.IMREAD_UNCHANGED)
        if bgr is None or depth_raw is None:
            raise OSError(f"cannot read scene {image['id']} under {self.root}")
        anns = self.annotations[image["id"]]
        masks = (
            decode_rle([a["segmentation"] for a in anns]).astype(np.uint8)
            if anns
            else np.zeros((0, *bgr.shape[:2]), np.uint8)
        )
        return SceneArrays(
            rgb=cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB),
            depth_m=depth_png_to_metres(depth_raw, image.get("depth_unit_m", 0.001)),
            masks=masks,
            materials=tuple(a.get("material", "plain") for a in anns),
        )

    def __getitem__(self, index: int) -> Sample:
        scene = resize_scene(self.load_raw(index), self.size)
        if self.augmenter is not None:
            scene = self.augmenter(scene)
        keep = scene.masks.sum(axis=(1, 2)) >= 4  # also for a scene with no objects
        masks = scene.masks[keep]
        materials = tuple(m for m, k in zip(scene.materials, keep, strict=True) if k)
        try:
            depth = preprocess_depth(scene.depth_m).normalized
            usable = True
        except DepthUnusableError:
            depth, usable = np.zeros(scene.depth_m.shape, np.float32), False
        return Sample(
            image_id=self.images[index]["id"],
            rgb=normalize_rgb(scene.rgb),
            depth=depth[None],
            depth_usable=usable,
            boxes=masks_to_boxes(masks),
            masks=masks,
            materials=materials,
        )


def resize_scene(scene: SceneArrays, size: tuple[int, int]) -> SceneArrays:
    """Resize all arrays of a scene to (height, width); nearest for depth and masks."""
    h, w = size
    if scene.rgb.shape[:2] == (h, w):
        return scene
    return SceneArrays(
        rgb=cv2.resize(scene.rgb, (w, h), interpolation=cv2.INTER_AREA),
        depth_m=cv2.resize(scene.depth_m, (w, h), interpolation=cv2.INTER_NEAREST),
        masks=np.stack(
            [cv2.resize(m, (w, h), interpolation=cv2.INTER_NEAREST) for m in scene.masks]
        )
        if len(scene.masks)
        else np.zeros((0, h, w), np.uint8),
        materials=scene.materials,
    )


def masks_to_boxes(masks: np.ndarray) -> np.ndarray:
    """uint8/bool [K, H, W] -> float32 [K, 4] xyxy (exclusive right/bottom edges)."""
    boxes = np.zeros((len(masks), 4), np.float32)
    for i, m in enumerate(masks):
        ys, xs = np.nonzero(m)
        boxes[i] = (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1)
    return boxes
