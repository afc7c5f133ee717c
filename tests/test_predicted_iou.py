"""The predicted-IoU head: its target, its wiring into the model's passes, and old weights."""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")

from model_export.model import ModelConfig, build_model  # noqa: E402
from model_export.model.predicted_iou import best_mask_iou  # noqa: E402
from service.contract import PREDICTED_IOU  # noqa: E402

SHAPE = (40, 60)


def _truth() -> torch.Tensor:
    gt = torch.zeros(2, *SHAPE, dtype=torch.uint8)
    gt[0, 10:30, 10:30] = 1  # 400 px
    gt[1, 5:15, 40:60] = 1  # 200 px
    return gt


def test_the_target_is_the_best_mask_iou_with_any_object() -> None:
    full = torch.ones(3, 1, 28, 28)
    boxes = torch.tensor(
        [
            [10.0, 10.0, 30.0, 30.0],  # exactly object 0
            [10.0, 10.0, 30.0, 20.0],  # its top half
            [40.0, 5.0, 60.0, 15.0],  # exactly object 1
        ]
    )
    iou = best_mask_iou(full, boxes, _truth(), SHAPE)
    assert torch.allclose(iou, torch.tensor([1.0, 0.5, 1.0]), atol=0.03)
    # A mask that is empty inside its box covers nothing.
    assert best_mask_iou(torch.zeros(1, 1, 28, 28), boxes[:1], _truth(), SHAPE).item() == 0.0
    # No objects in the image, or no detections: zeros of the detections' count.
    assert best_mask_iou(full, boxes, _truth()[:0], SHAPE).tolist() == [0.0] * 3
    assert best_mask_iou(full[:0], boxes[:0], _truth(), SHAPE).shape == (0,)


def test_every_pass_gets_a_predicted_iou_per_detection_in_0_1() -> None:
    torch.manual_seed(0)
    model = build_model(ModelConfig(input_height=64, input_width=96, predicted_iou_head=True))
    model.eval().roi_heads.score_thresh = 0.0
    presence = torch.ones(1, 2)
    with torch.no_grad():
        features = model.extract(torch.randn(1, 3, 64, 96), torch.rand(1, 1, 64, 96), presence)
        passes, _ = model.detect_passes(features, presence, (64, 96))
    for d in passes.values():
        assert len(d["scores"]) > 0
        assert d[PREDICTED_IOU].shape == d["scores"].shape
        assert ((d[PREDICTED_IOU] > 0) & (d[PREDICTED_IOU] < 1)).all()


def test_a_model_without_the_head_has_no_predicted_iou_and_loads_old_weights() -> None:
    old = build_model(ModelConfig(input_height=64, input_width=96))
    assert old.predicted_iou_head is None
    assert not any(k.startswith("predicted_iou_head.") for k in old.state_dict())
    new = build_model(ModelConfig(input_height=64, input_width=96, predicted_iou_head=True))
    missing, unexpected = new.load_state_dict(old.state_dict(), strict=False)
    assert not unexpected and missing and all(k.startswith("predicted_iou_head.") for k in missing)
