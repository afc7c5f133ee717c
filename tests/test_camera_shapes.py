"""Any camera at its own shape: a dynamic-input model is fed the upload at its own aspect ratio
(short side at the model's, padded only to the network's stride), training sees other camera
shapes, and the API answers at the upload's size."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from api_helpers import files_of, png_bytes

from model_export.data.augment import Augmenter, SceneArrays
from service.inference.session import ModelInfo, OnnxModel
from service.perception.letterbox import INPUT_STRIDE, Letterbox
from service.perception.masks import decode_rle

# RealSense D435 (16:9 twice), Zivid 2 (16:10), a 4:3 camera, Azure Kinect.
CAMERAS = [(640, 480), (1280, 720), (848, 480), (1944, 1200), (640, 576)]


@pytest.mark.parametrize(("width", "height"), CAMERAS)
def test_short_side_fit_keeps_the_aspect_and_pads_only_to_the_stride(
    width: int, height: int
) -> None:
    box = Letterbox.at_short_side(width, height, 240)
    assert box.content_height == 240
    assert abs(box.content_width / box.content_height - width / height) < 1 / 240
    assert box.input_width % INPUT_STRIDE == 0 and box.input_height % INPUT_STRIDE == 0
    assert 0 <= box.input_width - box.content_width < INPUT_STRIDE
    assert box.input_height == 240  # 240 = 15 x 16: a 4:3 upload needs no padding at all
    assert (width, height) != (640, 480) or not box.padded


def test_an_extreme_strip_is_letterboxed_not_blown_up() -> None:
    box = Letterbox.at_short_side(4096, 2, 240)
    assert box.input_width <= 2.5 * 240 + INPUT_STRIDE and box.content_height >= 1


def test_model_info_fits_a_fixed_model_by_letterbox_and_a_dynamic_one_at_its_shape() -> None:
    fixed = ModelInfo("m", "m", "0", "gated", 240, 320, 28, 0.5)
    dynamic = ModelInfo("m", "m", "0", "gated", 240, 320, 28, 0.5, input_stride=16)
    assert (fixed.letterbox(1280, 720).input_width, fixed.letterbox(1280, 720).input_height) == (
        320,
        240,
    )
    wide = dynamic.letterbox(1280, 720)
    assert (wide.input_width, wide.input_height, wide.content_width) == (432, 240, 427)
    tall = dynamic.letterbox(1280, 720, short_side=480)
    assert (tall.input_width, tall.input_height) == (864, 480)
    assert (fixed.input_label, dynamic.input_label) == ("320x240", "any shape, short side 240")


def test_training_reframes_scenes_to_other_camera_shapes() -> None:
    h, w = 240, 320
    masks = np.zeros((1, h, w), np.uint8)
    masks[0, 100:140, 150:200] = 1
    rgb = np.zeros((h, w, 3), np.uint8)
    rgb[masks[0] == 1] = 255
    scene = SceneArrays(rgb, np.ones((h, w), np.float32), masks, ("plain",))
    aspects, sides = set(), set()
    for seed in range(40):
        out, side = Augmenter(np.random.default_rng(seed)).reframe(scene, 240)
        ch, cw = out.rgb.shape[:2]
        assert out.masks.shape[1:] == (ch, cw) and out.depth_m.shape == (ch, cw)
        # The crop moves image and masks together.
        assert np.array_equal(out.rgb[..., 0] == 255, out.masks[0] == 1)
        aspects.add(round(cw / ch, 2))
        sides.add(side)
        assert 1.0 - 0.01 <= cw / ch <= 16 / 9 + 0.01 and 208 <= side <= 320
    assert len(aspects) > 5 and 240 in sides and len(sides) > 5


def test_a_batch_of_shapes_is_padded_to_its_largest() -> None:
    pytest.importorskip("torch")
    from model_export.data.dataset import Sample
    from model_export.training.loop import collate

    def sample(h: int, w: int) -> Sample:
        masks = np.ones((1, h, w), np.uint8)
        boxes = np.array([[0, 0, w, h]], np.float32)
        return Sample(
            0,
            np.ones((3, h, w), np.float32),
            np.ones((1, h, w), np.float32),
            True,
            boxes,
            masks,
            ("plain",),
        )

    rgb, depth, targets = collate([sample(240, 320), sample(208, 432)])
    assert rgb.shape == (2, 3, 240, 432) and depth.shape == (2, 1, 240, 432)
    assert targets[1]["masks"].shape == (1, 240, 432)
    assert float(rgb[1, :, 208:].abs().sum()) == 0 and float(rgb[0, :, :, 320:].abs().sum()) == 0
    assert targets[1]["boxes"].tolist() == [[0, 0, 432, 208]]


@pytest.mark.slow
def test_a_dynamic_export_runs_any_shape_as_eager_torch_does(tmp_path: Path) -> None:
    """One ONNX graph for every camera: at shapes other than the one it was traced at,
    onnxruntime gives eager torch's detections; its trunks hold no BatchNormalization."""
    torch = pytest.importorskip("torch")
    import onnx

    from model_export.evaluation.predict import OnnxPredictor, TorchPredictor
    from model_export.export.graph import export_onnx
    from model_export.model import build_model, model_config

    torch.manual_seed(0)
    model = build_model(model_config("gated", "efficientnet_lite0", (240, 320)), imagenet=True)
    model.roi_heads.score_thresh = 0.05  # random heads score low: keep some detections
    model.eval()
    path = tmp_path / "dynamic.onnx"
    export_onnx(model, path, ("fused", "rgb", "depth"), "dynamic", "0")
    graph = onnx.load(str(path)).graph
    assert not [n for n in graph.node if n.op_type == "BatchNormalization"]
    assert [d.dim_param for d in graph.input[0].type.tensor_type.shape.dim[2:]] == [
        "height",
        "width",
    ]
    eager, runtime = TorchPredictor(model), OnnxPredictor(path)
    rng = np.random.default_rng(0)
    compared = 0
    for h, w in ((240, 432), (480, 640), (240, 384)):
        rgb = rng.standard_normal((3, h, w), dtype=np.float32)
        depth = rng.random((1, h, w), dtype=np.float32)
        a, b = (
            eager(rgb, depth, np.ones(2, np.float32)),
            runtime(rgb, depth, np.ones(2, np.float32)),
        )
        for condition, det in a.passes.items():
            other = b.passes[condition]
            assert len(det.scores) == len(other.scores), (h, w, condition)
            np.testing.assert_allclose(det.boxes, other.boxes, atol=0.05)
            np.testing.assert_allclose(det.scores, other.scores, atol=1e-3)
            compared += len(det.scores)
    assert compared > 0


@pytest.mark.slow
def test_a_fixed_input_checkpoint_exports_with_a_dynamic_input(tmp_path: Path) -> None:
    """``--dynamic-input`` is an inference-only setting: 0.4.2's weights (trained at a fixed
    240x320) load with or without one, its short side the trained input's, and export to a
    graph of any height and width that onnxruntime runs as eager torch does."""
    pytest.importorskip("torch")
    import onnx

    from model_export.checkpoint.load import load_checkpoint
    from model_export.evaluation.predict import OnnxPredictor, TorchPredictor
    from model_export.export.graph import export_onnx

    weights = Path(__file__).resolve().parent.parent / "models" / "mmrnet_default.weights.pt"
    fixed, _ = load_checkpoint(weights, {"dynamic_input": False})
    model, _ = load_checkpoint(weights, {"dynamic_input": True})
    assert fixed.config.short_side is None and model.config.short_side == 240
    with pytest.raises(ValueError, match="not inference-only"):
        load_checkpoint(weights, {"fpn_channels": 32})
    model.roi_heads.score_thresh = 0.05  # random pixels score low: keep some detections
    path = tmp_path / "dynamic.onnx"
    export_onnx(model, path, ("fused", "rgb", "depth"), "dynamic", "0")
    dims = onnx.load(str(path)).graph.input[0].type.tensor_type.shape.dim[2:]
    assert [d.dim_param for d in dims] == ["height", "width"]
    rng = np.random.default_rng(0)
    rgb = rng.standard_normal((3, 240, 432), dtype=np.float32)
    depth = rng.random((1, 240, 432), dtype=np.float32)
    presence = np.ones(2, np.float32)
    a, b = TorchPredictor(model)(rgb, depth, presence), OnnxPredictor(path)(rgb, depth, presence)
    assert sum(len(d.scores) for d in a.passes.values()) > 0
    for condition, det in a.passes.items():
        np.testing.assert_allclose(det.scores, b.passes[condition].scores, atol=1e-3)
        np.testing.assert_allclose(det.boxes, b.passes[condition].boxes, atol=0.05)


@pytest.mark.parametrize(("width", "height"), CAMERAS[:4])
def test_uploads_of_every_camera_answer_masks_at_their_own_size(
    client, scene: tuple[np.ndarray, np.ndarray], width: int, height: int
) -> None:
    rgb, depth = scene
    # The sample scene at the camera's size and shape (stretched: the point is the geometry).
    rgb = cv2.resize(rgb, (width, height), interpolation=cv2.INTER_LINEAR)
    depth = cv2.resize(depth, (width, height), interpolation=cv2.INTER_NEAREST)
    r = client.post("/v1/segment", files=files_of(rgb=png_bytes(rgb), depth=png_bytes(depth)))
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["objects"], "the model found nothing"
    assert (body["image"]["width"], body["image"]["height"]) == (width, height)
    masks = decode_rle([o["mask"] for o in body["objects"]])
    assert masks.shape[1:] == (height, width)
    for o, m in zip(body["objects"], masks, strict=True):
        x0, y0, x1, y1 = o["box"]
        assert 0 <= x0 < x1 <= width and 0 <= y0 < y1 <= height
        ys, xs = np.nonzero(m)  # the mask lies in its box
        assert xs.min() >= x0 - 1 and xs.max() <= x1 + 1
        assert ys.min() >= y0 - 1 and ys.max() <= y1 + 1


MODELS = Path(__file__).resolve().parent.parent / "models"
# Both bundled models have a dynamic input: the served default (0.4.3: 0.4.2's weights) and its
# pretrained-trunk successor.
DYNAMIC_MODELS = [MODELS / "mmrnet_default.onnx", MODELS / "mmrnet_lite0.onnx"]


def mask_iou_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    inter = np.einsum("ahw,bhw->ab", a.astype(np.float32), b.astype(np.float32))
    union = a.sum((1, 2))[:, None] + b.sum((1, 2))[None] - inter
    return inter / np.maximum(union, 1)


@pytest.mark.parametrize("model", DYNAMIC_MODELS, ids=lambda p: p.stem)
def test_a_wider_frame_of_the_same_scene_gets_the_same_masks(
    make_client, scene: tuple[np.ndarray, np.ndarray], model: Path
) -> None:
    """The sample scene padded to 16:9 (black bars on the right; depth there at the floor's
    distance) and as it is, through the HTTP API of each bundled model: the masks of the 4:3
    answer are found again (mean best-match mask IoU >= 0.85; 0.4.2's letterboxing gave 0.74)."""
    assert OnnxModel(model, 1).info.dynamic_short_side == 240, f"{model}: not a dynamic input"
    client = make_client(model_path=model, safety_policy="mc")
    rgb, depth = scene
    h, w = rgb.shape[:2]
    wide = round(h * 16 / 9)
    rgb_wide = np.zeros((h, wide, 3), rgb.dtype)
    rgb_wide[:, :w] = rgb
    depth_wide = np.full((h, wide), depth.max(), depth.dtype)
    depth_wide[:, :w] = depth
    answers = []
    for r, d in ((rgb, depth), (rgb_wide, depth_wide)):
        response = client.post("/v1/segment", files=files_of(rgb=png_bytes(r), depth=png_bytes(d)))
        assert response.status_code == 200, response.text
        objects = response.json()["objects"]
        assert objects, "the model found nothing"
        answers.append(decode_rle([o["mask"] for o in objects]))
    narrow, wide_masks = answers[0], answers[1][:, :, :w]
    best = mask_iou_matrix(narrow, wide_masks).max(axis=1)
    assert best.mean() >= 0.85, (best.round(2).tolist(), len(narrow), len(wide_masks))
