"""Train/serve parity: a scene through the dataset and the same scene uploaded to the service
give the model the same inputs; uploads of another aspect ratio are letterboxed, not squashed.

The dataset path is ``BinPickingDataset`` (what training and evaluation read); the service path
is the dataplane's decode -> sensor health -> preprocess chain (``rgb_input``/``depth_input``
and ``decide_condition``), the scene's RGB uploaded as PNG and its depth as a 16-bit PNG in mm.
Both are lossless, and both paths run the same letterbox and preprocessing code, so the inputs
must agree exactly, presence included.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from api_helpers import files_of, png_bytes
from pycocotools import mask as mask_utils

from model_export.data.dataset import BinPickingDataset
from model_export.training.loop import batch_presence
from service.contract import CONDITIONS, Condition, Modality
from service.dataplane.conditions import decide_condition
from service.dataplane.decode import rgb_size
from service.dataplane.inputs import depth_input, rgb_input
from service.dataplane.postprocess import detections_at
from service.dataplane.result import SegmentParams
from service.dataplane.segment import run_segment
from service.inference.session import ModelInfo, ModelOutput, PassOutput
from service.perception.letterbox import Letterbox
from service.perception.masks import decode_rle
from service.perception.preprocess import DepthRange, PreprocessParams
from service.settings import Settings

SAMPLE = Path(__file__).parent / "data" / "sample"
H_IN, W_IN = 240, 320  # the bundled model's input size
# Every preprocessing parameter off its default: the service must take them from the model.
CUSTOM = PreprocessParams(
    depth_range=DepthRange(0.3, 0.75),
    depth_max_invalid_fraction=0.5,
    rgb_mean=(0.5, 0.4, 0.3),
    rgb_std=(0.2, 0.25, 0.3),
    letterbox_rgb_pad=114,
)


def info(preprocessing: PreprocessParams | None = None) -> ModelInfo:
    """A model's description with the bundled model's input size and ``preprocessing``."""
    p = preprocessing or PreprocessParams()
    return ModelInfo("parity", "parity", "0", "gated", H_IN, W_IN, 28, 0.5, {}, {}, p)


def sample_scene() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The repo's sim scene: RGB uint8 [H, W, 3], depth uint16 mm, instance masks [K, H, W]."""
    rgb = cv2.cvtColor(cv2.imread(str(SAMPLE / "rgb.png"), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    depth = cv2.imread(str(SAMPLE / "depth.png"), cv2.IMREAD_UNCHANGED)
    anns = json.loads((SAMPLE / "annotations.json").read_text())["annotations"]
    return rgb, depth, decode_rle([a["segmentation"] for a in anns]).astype(np.uint8)


def variant(name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The sim scene as stored, at other sizes and aspect ratios, or with unusable depth."""
    rgb, depth, masks = sample_scene()
    if name == "16:9":
        return rgb[30:210], depth[30:210], masks[:, 30:210]
    if name == "portrait":  # 3:4
        return rgb[:, 70:250], depth[:, 70:250], masks[:, :, 70:250]
    if name in ("2x", "16:9 at 4x"):
        if name == "16:9 at 4x":
            rgb, depth, masks = rgb[30:210], depth[30:210], masks[:, 30:210]
            f = 4
        else:
            f = 2
        up = (rgb.shape[1] * f, rgb.shape[0] * f)
        return (
            cv2.resize(rgb, up, interpolation=cv2.INTER_LINEAR),
            cv2.resize(depth, up, interpolation=cv2.INTER_NEAREST),
            np.stack([cv2.resize(m, up, interpolation=cv2.INTER_NEAREST) for m in masks]),
        )
    if name == "constant depth":  # passes preprocess_depth, fails the health check
        return rgb, np.full_like(depth, 700), masks
    if name == "mostly invalid depth":
        holed = depth.copy()
        holed.reshape(-1)[np.random.default_rng(0).random(depth.size) < 0.95] = 0
        return rgb, holed, masks
    assert name == "as stored"
    return rgb, depth, masks


def write_scene(root: Path, rgb: np.ndarray, depth: np.ndarray, masks: np.ndarray) -> None:
    """One scene in the dataset layout (docs/contracts.md, section 1)."""
    root.mkdir(parents=True)
    cv2.imwrite(str(root / "rgb.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(root / "depth.png"), depth)
    h, w = depth.shape
    anns = []
    for k, m in enumerate(masks):
        rle = mask_utils.encode(np.asfortranarray(m))
        rle["counts"] = rle["counts"].decode("ascii")
        anns.append({"id": k, "image_id": 0, "category_id": 1, "segmentation": rle})
    image = {"id": 0, "file_name": "rgb.png", "depth_file_name": "depth.png",
             "depth_unit_m": 0.001, "height": h, "width": w}  # fmt: skip
    coco = {"images": [image], "annotations": anns, "categories": [{"id": 1, "name": "object"}]}
    (root / "annotations.json").write_text(json.dumps(coco))


@pytest.mark.parametrize(
    ("name", "params"),
    [
        ("as stored", PreprocessParams()),
        ("2x", PreprocessParams()),
        ("16:9", PreprocessParams()),
        ("portrait", PreprocessParams()),
        ("16:9 at 4x", PreprocessParams()),
        ("portrait", CUSTOM),
        ("constant depth", PreprocessParams()),
        ("mostly invalid depth", PreprocessParams()),
    ],
)
def test_the_dataset_and_the_service_feed_the_model_the_same_inputs(
    tmp_path: Path, name: str, params: PreprocessParams
) -> None:
    rgb_img, depth_mm, masks = variant(name)
    write_scene(tmp_path / "scene", rgb_img, depth_mm, masks)
    sample = BinPickingDataset(tmp_path / "scene", (H_IN, W_IN), preprocessing=params)[0]

    rgb_png, depth_png = png_bytes(rgb_img), png_bytes(depth_mm)
    settings, model = Settings(), info(params)
    frame = rgb_size(rgb_png, settings.max_pixels)
    rgb = rgb_input(rgb_png, frame, settings, model)
    depth = depth_input(depth_png, frame, settings, None, model)
    condition = decide_condition({Modality.RGB: rgb.health, Modality.DEPTH: depth.health})

    assert rgb.model_input is not None
    np.testing.assert_array_equal(sample.rgb, rgb.model_input)
    # The session feeds zeros for an absent modality (OnnxModel.run), the dataset too.
    served_depth = depth.model_input if depth.model_input is not None else np.zeros((H_IN, W_IN))
    np.testing.assert_array_equal(sample.depth[0], served_depth)
    np.testing.assert_array_equal(sample.presence(Condition.FUSED), condition.presence)
    usable = name not in ("constant depth", "mostly invalid depth")
    assert sample.depth_usable is usable and (condition is Condition.FUSED) is usable
    # The targets are letterboxed with the inputs: the masks still cover their objects.
    lb = Letterbox.fit(rgb_img.shape[1], rgb_img.shape[0], W_IN, H_IN)
    assert not sample.masks[:, : lb.top].any() and not sample.masks[:, :, : lb.left].any()


def test_depth_the_service_treats_as_absent_is_trained_as_absent(tmp_path: Path) -> None:
    """Constant depth passes preprocess_depth but not the health check: the service drops it,
    so training must see it absent (presence 0), not as zeros with presence 1."""
    write_scene(tmp_path / "scene", *variant("constant depth"))
    sample = BinPickingDataset(tmp_path / "scene")[0]
    assert not sample.depth_usable and not sample.depth.any()
    assert sample.presence(Condition.FUSED).tolist() == [1.0, 0.0]
    assert sample.presence(Condition.RGB_ONLY).tolist() == [1.0, 0.0]
    # Neither input left: trained as the service answers RGB with unusable depth.
    assert sample.presence(Condition.DEPTH_ONLY).tolist() == [1.0, 0.0]
    usable_flags = torch.tensor([False, True])
    assert batch_presence(Condition.DEPTH_ONLY, usable_flags).tolist() == [[1, 0], [0, 1]]
    assert batch_presence(Condition.FUSED, usable_flags).tolist() == [[1, 0], [1, 1]]
    usable = BinPickingDataset(SAMPLE)[0]
    assert [usable.presence(c).tolist() for c in CONDITIONS] == [
        list(c.presence) for c in CONDITIONS
    ]


# --- letterboxed uploads ------------------------------------------------------------------------


def test_letterbox_geometry_round_trips() -> None:
    lb = Letterbox.fit(1280, 720, W_IN, H_IN)
    assert (lb.content_width, lb.content_height, lb.left, lb.top) == (320, 180, 0, 30)
    assert lb.scale == (4.0, 4.0)
    portrait = Letterbox.fit(360, 640, W_IN, H_IN)
    assert (portrait.content_width, portrait.content_height, portrait.left) == (135, 240, 92)
    box = np.array([[92 + 39, 111, 92 + 84, 156]], np.float32)  # model-input pixels
    sy, sx = portrait.scale
    image_box = portrait.to_content(box) * np.array([sx, sy, sx, sy], np.float32)
    np.testing.assert_allclose(image_box, [[104, 296, 224, 416]], atol=1e-4)
    same = Letterbox.fit(640, 480, W_IN, H_IN)
    assert not same.padded and same.scale == (2.0, 2.0)
    gates = np.zeros((2, H_IN // 8, W_IN // 8))
    assert lb.content(gates, channels_first=True).shape == (2, 24, 40)
    assert same.content(gates, channels_first=True) is gates
    assert lb.content(np.zeros((H_IN, W_IN, 3))).shape == (180, 320, 3)


@dataclass
class SquareFinder:
    """A stand-in model that "detects" the white square in its RGB input (its box, a full
    mask) and records what it was fed."""

    info: ModelInfo = field(default_factory=info)
    fed: list[tuple[np.ndarray | None, np.ndarray | None]] = field(default_factory=list)

    def run(
        self, rgb: np.ndarray | None, depth: np.ndarray | None, presence: tuple[float, float]
    ) -> ModelOutput:
        assert rgb is not None
        self.fed.append((rgb, depth))
        ys, xs = np.nonzero(rgb[0] > 1.5)  # normalised red: white is 2.25, the grey ~0
        box = np.array([[xs.min(), ys.min(), xs.max() + 1, ys.max() + 1]], np.float32)
        p = PassOutput(box, np.array([0.9], np.float32), np.ones((1, 28, 28), np.float32))
        return ModelOutput({c: p for c in CONDITIONS}, np.full((2, 30, 40), 0.5, np.float32))


def square_upload(width: int, height: int, x: int, y: int, side: int) -> tuple[bytes, bytes]:
    """Grey noise with a white ``side`` square at (x, y); depth 0.9 m, the square at 0.8 m."""
    rng = np.random.default_rng(0)
    rgb = rng.integers(110, 146, (height, width, 3), dtype=np.uint8)
    rgb[y : y + side, x : x + side] = 255
    depth = np.full((height, width), 900, np.uint16)
    depth[y : y + side, x : x + side] = 800
    return png_bytes(rgb), png_bytes(depth)


@pytest.mark.parametrize(
    ("width", "height", "x", "y", "gate_shape"),
    [(640, 360, 200, 100, (2, 24, 40)), (360, 640, 104, 296, (2, 30, 18))],
    ids=["16:9", "portrait"],  # portrait: 9:16
)
def test_uploads_of_another_aspect_ratio_are_letterboxed_not_squashed(
    width: int, height: int, x: int, y: int, gate_shape: tuple[int, int, int]
) -> None:
    side = 120
    model = SquareFinder()
    params = SegmentParams(0.5, 0.72, 0.5, None, False)
    settings = Settings(safety_policy="mc")  # the square finder has no risk model
    result = run_segment(model, settings, params, *square_upload(width, height, x, y, side), "r")
    lb = Letterbox.fit(width, height, W_IN, H_IN)
    assert lb.padded and result.mode is Condition.FUSED

    # What the model saw: the square still square, the padding black, depth inpainted there.
    rgb, depth = model.fed[0]
    assert rgb is not None and depth is not None
    ys, xs = np.nonzero(rgb[0] > 1.5)
    scaled = round(side * min(W_IN / width, H_IN / height))
    assert xs.max() + 1 - xs.min() == ys.max() + 1 - ys.min() == scaled
    pad = np.ones((H_IN, W_IN), bool)
    pad[lb.region] = False
    black = (0 - np.array(PreprocessParams().rgb_mean)) / np.array(PreprocessParams().rgb_std)
    np.testing.assert_allclose(rgb[:, pad], np.repeat(black[:, None], pad.sum(), 1), rtol=1e-6)
    assert np.isfinite(depth).all()

    # What came back: in upload pixels, the square's own box and mask, nothing squashed.
    (obj,) = result.objects
    assert obj.box == [x, y, x + side, y + side]
    assert obj.rle["size"] == [height, width]
    mask = decode_rle([obj.rle])[0]
    truth = np.zeros((height, width), bool)
    truth[y : y + side, x : x + side] = True
    assert (mask & truth).sum() / (mask | truth).sum() > 0.97
    # The overlay's picture and the gate map cover the upload only, at its aspect ratio.
    assert result.background.shape[:2] == (lb.content_height, lb.content_width)
    assert result.gate_weights is not None and result.gate_weights.shape == gate_shape


def test_the_padding_does_not_count_against_the_depth_invalid_limit() -> None:
    """80% of a portrait depth map invalid passes the 90% limit, as at the model's aspect
    ratio; counting the letterbox padding (58% of the input) would refuse it."""
    rgb_png, _ = square_upload(360, 640, 104, 296, 120)
    yy, xx = np.mgrid[:640, :360]
    depth = np.where((yy // 8 + xx // 8) % 5 == 0, 800 + yy // 8, 0).astype(np.uint16)
    settings, model = Settings(), info()
    frame = rgb_size(rgb_png, settings.max_pixels)
    d = depth_input(png_bytes(depth), frame, settings, None, model)
    assert d.health.ok and d.model_input is not None, d.health


@pytest.mark.parametrize(
    ("rows", "cols", "gate_shape"),
    # The gate map (stride 8) over the upload at its own aspect ratio, short side 240: 180x320
    # is seen at 240x427, 240x180 at 320x240.
    [(slice(30, 210), slice(None), (2, 30, 54)), (slice(None), slice(70, 250), (2, 40, 30))],
    ids=["16:9", "portrait"],
)
def test_the_bundled_model_serves_uploads_of_other_shapes(
    client, rows: slice, cols: slice, gate_shape: tuple[int, int, int]
) -> None:
    """The sim scene cropped to 16:9 and to portrait, through the API: detections in upload
    pixels, the overlay at the upload's aspect ratio, the gate map over the upload only."""
    rgb, depth, _ = sample_scene()
    files = files_of(rgb=png_bytes(rgb[rows, cols]), depth=png_bytes(depth[rows, cols]))
    h, w = rgb[rows, cols].shape[:2]
    body = client.post("/v1/segment", files=files).json()
    assert body["mode"] == "fused" and body["image"] == {"width": w, "height": h}
    assert len(body["objects"]) >= 8
    for o in body["objects"]:
        x0, y0, x1, y1 = o["box"]
        assert 0 <= x0 < x1 <= w and 0 <= y0 < y1 <= h
    request = client.get(f"/v1/requests/{body['request_id']}").json()
    assert np.array(request["gate_weights"]).shape == gate_shape
    for png in (
        client.post("/v1/segment/overlay", files=files).content,
        client.get(f"/v1/requests/{body['request_id']}/overlay.png?view=passes").content,
    ):
        img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
        assert img.shape[:2] == (h, w)


def test_a_detection_in_the_letterbox_padding_is_not_an_object() -> None:
    """A 16:9 upload in a 4:3 input: a box wholly in the top band is dropped, with its mask."""
    lb = Letterbox.fit(640, 360, 320, 240)
    assert lb.top > 10
    boxes = np.array([[10, 0, 50, lb.top - 2], [10, lb.top + 5, 60, lb.top + 40]], np.float32)
    output = PassOutput(boxes, np.array([0.9, 0.8], np.float32), np.ones((2, 28, 28), np.float32))
    fused = detections_at(output, 0.5, lb)
    assert len(fused) == 1 and fused.scores.tolist() == [pytest.approx(0.8)]
    assert len(fused.rles) == 1 and fused.areas[0] > 0
