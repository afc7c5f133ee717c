"""Mask pasting (in full and on the 3D stage's grid) and COCO RLE round trips."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from service.perception.masks import (
    decode_rle,
    encode_rle,
    paste_mask,
    paste_masks,
    paste_window,
)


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


@pytest.mark.parametrize("step", [2, 3, 4])
def test_a_paste_at_a_step_samples_exactly_where_the_full_paste_does(step: int) -> None:
    rng = np.random.default_rng(step)
    scale = (2.0, 2.0)
    for _ in range(50):
        prob = cv2.GaussianBlur(rng.random((28, 28)).astype(np.float32), (5, 5), 0)
        x0, y0 = rng.uniform(0, 100, 2)
        box = np.array([x0, y0, x0 + rng.uniform(30, 140), y0 + rng.uniform(30, 140)])
        window = paste_window(box, 480, 640, scale)
        full = paste_mask(box, prob, window, scale=scale)
        np.testing.assert_array_equal(
            paste_mask(box, prob, window, scale=scale, step=step), full[::step, ::step]
        )


def test_an_empty_window_pastes_to_an_empty_mask_at_any_step() -> None:
    box = np.array([50.0, 10.0, 60.0, 20.0])
    window = paste_window(box, 30, 40)  # the box lies right of the image
    assert window[2] == window[0] == 40
    for step, rows in ((1, 10), (3, 4)):
        mask = paste_mask(box, np.ones((28, 28), np.float32), window, step=step)
        assert mask.shape == (rows, 0)
