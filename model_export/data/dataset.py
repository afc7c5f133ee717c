"""Reader for the project's RGB-D dataset layout (docs/contracts.md, section 1).

The same layout is how real captured data is brought in. A sample is returned
preprocessed by the shared ``service.perception`` functions (letterbox, sensor health,
preprocess) with the service's rules, so the model trains on exactly what the service will
feed it: a scene is letterboxed to the model input as an upload is, and depth the service
would treat as absent (its health check fails or ``preprocess_depth`` refuses it) is absent
here too (zeros, and presence 0 in ``Sample.presence``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from model_export.data.augment import Augmenter, SceneArrays
from service.contract import Condition
from service.perception.letterbox import DEPTH_PAD_M, Letterbox
from service.perception.masks import decode_rle
from service.perception.preprocess import (
    DepthUnusableError,
    PreprocessParams,
    depth_png_to_metres,
    normalize_rgb,
    preprocess_depth,
)
from service.perception.sensor_health import HealthThresholds, check_depth


@dataclass(frozen=True)
class Sample:
    """One preprocessed scene: model inputs plus targets in model-input pixels."""

    image_id: int
    rgb: np.ndarray  # float32 [3, H, W], normalised
    depth: np.ndarray  # float32 [1, H, W], preprocessed to [0, 1]
    depth_usable: bool  # False: the service would treat this depth as absent (depth zeros)
    boxes: np.ndarray  # float32 [K, 4] xyxy
    masks: np.ndarray  # uint8 [K, H, W]
    materials: tuple[str, ...]

    def presence(self, condition: Condition) -> np.ndarray:
        """The model's ``presence`` input (rgb, depth) for this sample drawn under
        ``condition``, float32 [2] (``training_presence``)."""
        return np.array(training_presence(condition, self.depth_usable), np.float32)


def training_presence(condition: Condition, depth_usable: bool) -> tuple[float, float]:
    """(rgb, depth) presence of a sample drawn under ``condition``: depth the service would
    refuse is absent whatever the draw, as the service feeds it. A depth-only draw of such a
    sample (a request the service would refuse, no usable modality) is fed RGB only rather
    than dropped: rare (refused depth), and the batch keeps its size."""
    rgb, depth = condition.presence
    depth = depth if depth_usable else 0.0
    return (1.0, 0.0) if rgb == depth == 0 else (rgb, depth)


class BinPickingDataset:
    """Scenes of ``root/annotations.json`` at the model input size ``(height, width)``, or, for
    a model of dynamic input size, at their own aspect ratio with the short side ``short_side``
    (``Letterbox.at_short_side``: what the service feeds such a model), preprocessed with
    ``preprocessing`` (what export records in the ONNX metadata). Samples of one dataset may
    then differ in size: ``collate`` pads a batch to its largest."""

    def __init__(
        self,
        root: str | Path,
        size: tuple[int, int] | None = None,
        augmenter: Augmenter | None = None,
        limit: int | None = None,
        preprocessing: PreprocessParams | None = None,
        short_side: int | None = None,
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
        self.short_side = short_side
        self.augmenter = augmenter
        # None: the defaults, what every model so far was trained (and export records) with.
        self.preprocessing = preprocessing or PreprocessParams()
        # The service's depth limits: its health thresholds besides these are service settings
        # (their defaults here), not parameters of the model.
        self.health = HealthThresholds(
            depth_max_invalid_fraction=self.preprocessing.depth_max_invalid_fraction
        )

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

    def letterbox(self, index: int) -> Letterbox:
        """How scene ``index`` at its stored size maps into the model input, and back."""
        image = self.images[index]
        return self._fit(image["width"], image["height"], self.short_side)

    def _fit(self, width: int, height: int, short_side: int | None) -> Letterbox:
        if short_side is not None:
            return Letterbox.at_short_side(width, height, short_side)
        return Letterbox.fit(width, height, self.size[1], self.size[0])

    def __getitem__(self, index: int) -> Sample:
        raw = self.load_raw(index)
        # As the service checks an upload: health on the scene as stored, before resizing.
        p = self.preprocessing
        healthy = check_depth(raw.depth_m, p.depth_range, self.health).ok
        short_side = self.short_side
        if self.augmenter is not None and short_side is not None:  # another camera's shape
            raw, short_side = self.augmenter.reframe(raw, short_side)
        letterbox = self._fit(raw.rgb.shape[1], raw.rgb.shape[0], short_side)
        scene = letterbox_scene(raw, letterbox, p)
        if self.augmenter is not None:
            scene = self.augmenter(scene)
        keep = scene.masks.sum(axis=(1, 2)) >= 4  # also for a scene with no objects
        masks = scene.masks[keep]
        materials = tuple(m for m, k in zip(scene.materials, keep, strict=True) if k)
        depth, usable = model_depth(scene.depth_m, letterbox, p)
        if not healthy:  # absent, as the service treats it, whatever preprocessing makes of it
            depth, usable = np.zeros_like(depth), False
        return Sample(
            image_id=self.images[index]["id"],
            rgb=normalize_rgb(scene.rgb, p.rgb_mean, p.rgb_std),
            depth=depth[None],
            depth_usable=usable,
            boxes=masks_to_boxes(masks),
            masks=masks,
            materials=materials,
        )


def letterbox_scene(scene: SceneArrays, letterbox: Letterbox, p: PreprocessParams) -> SceneArrays:
    """A scene at the model input size, letterboxed as an upload is (``Letterbox.apply``):
    the service's resize for RGB, nearest for depth and masks, padded with ``p``'s RGB pad,
    invalid depth and no mask."""
    h, w = letterbox.input_height, letterbox.input_width
    masks = (
        np.stack([letterbox.apply(m, 0, nearest=True) for m in scene.masks])
        if len(scene.masks)
        else np.zeros((0, h, w), np.uint8)
    )
    return SceneArrays(
        rgb=letterbox.apply(scene.rgb, p.letterbox_rgb_pad),
        depth_m=letterbox.apply(scene.depth_m, DEPTH_PAD_M, nearest=True),
        masks=masks,
        materials=scene.materials,
    )


def model_depth(
    depth_m: np.ndarray, letterbox: Letterbox, p: PreprocessParams
) -> tuple[np.ndarray, bool]:
    """(``preprocess_depth``'s map of a letterboxed depth map, True), or (zeros, False) where
    it refuses it (too many invalid pixels inside the image: the padding does not count)."""
    try:
        depth = preprocess_depth(
            depth_m, p.depth_range, p.depth_max_invalid_fraction, region=letterbox.region
        )
    except DepthUnusableError:
        return np.zeros(depth_m.shape, np.float32), False
    return depth.normalized, True


def masks_to_boxes(masks: np.ndarray) -> np.ndarray:
    """uint8/bool [K, H, W] -> float32 [K, 4] xyxy (exclusive right/bottom edges)."""
    boxes = np.zeros((len(masks), 4), np.float32)
    for i, m in enumerate(masks):
        ys, xs = np.nonzero(m)
        boxes[i] = (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1)
    return boxes


def dataset_info(root: Path) -> dict[str, Any]:
    """The generator's record of a split (seed, size, pool), from its annotations.json."""
    info = json.loads((root / "annotations.json").read_text()).get("info", {})
    return {"path": str(root), **info}
