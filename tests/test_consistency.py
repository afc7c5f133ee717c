"""MC score (paper section 3.2) against hand-computed cases."""

from __future__ import annotations

import numpy as np
import pytest
from pycocotools import mask as mask_utils

from service.dataplane.rle import crop_to_rle, masks_to_rles
from service.perception.consistency import (
    average_matched_iou,
    box_consistency,
    box_iou,
    mask_consistency,
    mask_iou,
    mc_scores,
    miou,
)
from service.perception.masks import decode_rle, encode_rle, paste_masks

H, W = 40, 40
FUSED = np.array([[0, 0, 10, 10], [20, 20, 30, 30]], np.float32)
RGB = np.array([[0, 0, 10, 10], [5, 0, 15, 10]], np.float32)  # IoU with fused[0]: 1 and 1/3
DEPTH = np.array([[6, 0, 16, 10], [20, 20, 30, 30]], np.float32)  # 0.25 (dropped) and 1


def box_masks(boxes: np.ndarray) -> np.ndarray:
    out = np.zeros((len(boxes), H, W), bool)
    for i, (x0, y0, x1, y1) in enumerate(boxes.astype(int)):
        out[i, y0:y1, x0:x1] = True
    return out


def test_box_iou_values() -> None:
    iou = box_iou(RGB, FUSED)
    assert iou.shape == (2, 2)
    np.testing.assert_allclose(iou[:, 0], [1.0, 1 / 3])
    np.testing.assert_allclose(iou[:, 1], [0.0, 0.0])
    assert box_iou(DEPTH, FUSED)[0, 0] == pytest.approx(0.25)


def test_iou_of_exactly_threshold_is_dropped() -> None:
    iou = box_iou(np.array([[0, 0, 3, 10]]), np.array([[0, 0, 10, 10]]))
    assert iou[0, 0] == 0.3
    assert average_matched_iou(iou)[0] == 0.0


def test_average_matched_iou_drops_and_averages() -> None:
    iou = np.array([[0.9, 0.1], [0.5, 0.31], [0.2, 0.0]])
    np.testing.assert_allclose(average_matched_iou(iou), [0.7, 0.31])
    assert miou(iou) == pytest.approx((0.7 + 0.31) / 2)
    assert miou(np.zeros((3, 0))) is None


def test_box_mc_hand_computed() -> None:
    c = box_consistency(FUSED, {"rgb": RGB, "depth": DEPTH})
    np.testing.assert_allclose(c.per_modality["rgb"], [2 / 3, 0.0])
    np.testing.assert_allclose(c.per_modality["depth"], [0.0, 1.0])
    np.testing.assert_allclose(c.object_mc, [1 / 3, 0.5])
    assert c.modality_mc["rgb"] == pytest.approx(1 / 3)
    assert c.modality_mc["depth"] == pytest.approx(0.5)
    assert c.image_mc == pytest.approx(5 / 12)


@pytest.mark.parametrize("as_rle", [False, True])
def test_mask_mc_matches_box_mc_for_box_shaped_masks(as_rle: bool) -> None:
    fused, rgb, depth = box_masks(FUSED), box_masks(RGB), box_masks(DEPTH)
    if as_rle:
        fused, rgb, depth = encode_rle(fused), encode_rle(rgb), encode_rle(depth)
    c = mask_consistency(fused, {"rgb": rgb, "depth": depth})
    np.testing.assert_allclose(c.object_mc, [1 / 3, 0.5])
    assert c.image_mc == pytest.approx(5 / 12)


def test_mask_iou_shapes_and_partial_overlap() -> None:
    a = np.zeros((1, H, W), bool)
    b = np.zeros((1, H, W), bool)
    a[0, :10, :10] = True  # 100 px
    b[0, 5:15, :10] = True  # 100 px, 50 shared
    assert mask_iou(a, b)[0, 0] == pytest.approx(50 / 150)
    assert mask_iou(a[:0], b).shape == (0, 1)
    assert mask_iou(a, []).shape == (1, 0)


def test_no_source_detection_gives_zero_not_undefined() -> None:
    c = box_consistency(FUSED, {"rgb": np.zeros((0, 4)), "depth": FUSED})
    np.testing.assert_allclose(c.per_modality["rgb"], [0.0, 0.0])
    np.testing.assert_allclose(c.object_mc, [0.5, 0.5])
    assert c.image_mc == pytest.approx(0.5)


def test_no_fused_object_leaves_image_mc_undefined() -> None:
    c = box_consistency(np.zeros((0, 4)), {"rgb": RGB, "depth": DEPTH})
    assert c.object_mc.shape == (0,)
    assert c.image_mc is None
    assert c.modality_mc == {"rgb": None, "depth": None}


def test_mc_scores_box_and_mask_together() -> None:
    s = mc_scores(
        FUSED,
        encode_rle(box_masks(FUSED)),
        {"rgb": (RGB, box_masks(RGB)), "depth": (DEPTH, encode_rle(box_masks(DEPTH)))},
    )
    np.testing.assert_allclose(s.box.object_mc, s.mask.object_mc)


def test_identical_modalities_score_one() -> None:
    c = box_consistency(FUSED, {"rgb": FUSED, "depth": FUSED})
    np.testing.assert_allclose(c.object_mc, [1.0, 1.0])
    assert c.image_mc == 1.0


def test_rle_round_trip() -> None:
    rng = np.random.default_rng(0)
    masks = rng.random((3, 17, 23)) > 0.5
    rles = encode_rle(masks)
    assert all(isinstance(r["counts"], str) and r["size"] == [17, 23] for r in rles)
    np.testing.assert_array_equal(decode_rle(rles), masks)


def test_crop_rle_equals_full_frame_rle() -> None:
    """The service's crop-wise RLE encodes the same masks as pasting full frames."""
    rng = np.random.default_rng(1)
    n = 30
    x0, y0 = rng.uniform(-20, 300, n), rng.uniform(-20, 220, n)
    boxes = np.stack([x0, y0, x0 + rng.uniform(0.3, 60, n), y0 + rng.uniform(0.3, 60, n)], 1)
    boxes = boxes.astype(np.float32)
    probs = rng.random((n, 28, 28)).astype(np.float32)
    probs[0], probs[1] = 0.0, 1.0
    for scale, h, w in [((2.0, 2.0), 480, 640), ((1.0, 1.0), 240, 320), ((1.37, 2.11), 329, 675)]:
        full = paste_masks(boxes, probs, h, w, scale=scale)
        rles, areas = masks_to_rles(boxes, probs, h, w, scale)
        back = decode_rle(rles)
        assert back.shape == full.shape
        # equal up to float rounding at the 0.5 threshold (a pixel at most)
        assert np.abs(back.sum((1, 2)) - full.sum((1, 2))).max() <= 2
        np.testing.assert_array_equal(areas, back.sum((1, 2)))
        both = full.sum((1, 2)) > 0
        assert np.diag(mask_iou(full, rles))[both].min() > 0.97
    edge = np.zeros((3, 4), bool)
    edge[0, 0] = edge[2, 3] = True
    rle = crop_to_rle(edge, 5, 7, 10, 12)
    expect = np.zeros((10, 12), bool)
    expect[5:8, 7:11] = edge
    np.testing.assert_array_equal(decode_rle([rle])[0], expect)
    assert crop_to_rle(np.zeros((0, 0), bool), 0, 0, 4, 4)["size"] == [4, 4]


def test_crop_rle_is_pycocotools_own_encoding_of_the_full_frame() -> None:
    """Byte for byte, including crops of full height (runs crossing columns) and at edges."""
    rng = np.random.default_rng(2)
    h, w = 12, 9
    for top, left, ch, cw in [
        (0, 0, 12, 9),
        (0, 3, 12, 2),
        (4, 0, 8, 9),
        (2, 5, 3, 4),
        (11, 8, 1, 1),
    ]:
        for density in (0.0, 0.3, 0.9, 1.0):
            crop = rng.random((ch, cw)) < density
            full = np.zeros((h, w), bool)
            full[top : top + ch, left : left + cw] = crop
            expect = mask_utils.encode(np.asfortranarray(full.astype(np.uint8)))
            got = crop_to_rle(crop, top, left, h, w)
            assert got["counts"] == expect["counts"].decode("ascii"), (top, left, ch, cw, density)
            assert got["size"] == [h, w]
