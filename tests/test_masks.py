"""Mask pasting and COCO RLE round trips."""

from __future__ import annotations

import numpy as np

from service.perception.masks import decode_rle, encode_rle, paste_masks


def test_rle_round_trip_keeps_every_pixel() -> None:
    rng = np.random.default_rng(0)
    masks = rng.random((3, 37, 53)) > 0.6
    rles = encode_rle(masks)
    assert all(isinstance(r["counts"], str) for r in rles)
    assert np.array_equal(decode_rle(rles), masks)


def test_full_box_mask_pastes_to_the_box() -> None:
    boxes = np.array([[10, 20, 30, 50]], np.float32)
    masks = np.ones((1, 28, 28), np.float32)
    out = paste_masks(boxes, masks, 60, 80)
    ys, xs = np.nonzero(out[0])
    assert (xs.min(), xs.max(), ys.min(), ys.max()) == (10, 29, 20, 49)


def test_paste_scales_boxes_to_the_output_resolution() -> None:
    boxes = np.array([[10, 20, 30, 50]], np.float32)
    masks = np.ones((1, 28, 28), np.float32)
    out = paste_masks(boxes, masks, 120, 160, scale=(2.0, 2.0))
    ys, xs = np.nonzero(out[0])
    assert (xs.min(), xs.max(), ys.min(), ys.max()) == (20, 59, 40, 99)


def test_left_half_mask_pastes_to_left_half_and_clips_to_image() -> None:
    masks = np.zeros((2, 28, 28), np.float32)
    masks[:, :, :14] = 1.0
    boxes = np.array([[0, 0, 40, 40], [70, 50, 110, 90]], np.float32)  # second leaves the image
    out = paste_masks(boxes, masks, 60, 80)
    assert out[0, 10, 5] and not out[0, 10, 35]
    assert out[1].any() and out.shape == (2, 60, 80)
