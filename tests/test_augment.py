"""Training augmentation: the colour jitter's white balance and response curve."""

from __future__ import annotations

import numpy as np

from model_export.data.augment import Augmenter

GREY = np.full((8, 8, 3), 128, np.uint8)


def _colour_only(**kwargs: object) -> Augmenter:
    neutral = {"brightness": 0.0, "contrast": 0.0, "saturation": 0.0,
               "white_balance": (1.0, 1.0), "gamma": (1.0, 1.0)}  # fmt: skip
    return Augmenter(np.random.default_rng(0), **{**neutral, **kwargs})


def test_neutral_colour_jitter_keeps_the_image() -> None:
    assert np.array_equal(_colour_only()._colour(GREY), GREY)


def test_white_balance_scales_each_channel_on_its_own() -> None:
    out = _colour_only(white_balance=(0.5, 1.5))._colour(GREY)
    assert out.dtype == np.uint8
    means = out.reshape(-1, 3).mean(axis=0)
    assert np.ptp(means) > 10  # a colour cast: the channels no longer agree
    assert ((means >= 64) & (means <= 192)).all()  # each within its gain range


def test_gamma_bends_the_response_curve() -> None:
    out = _colour_only(gamma=(2.0, 2.0))._colour(GREY)
    assert np.all(out == int(255 * (128 / 255) ** 2))  # mid-grey darkens; 0 and 255 stay
    ends = np.array([[[0, 255, 0]]], np.uint8)
    assert np.array_equal(_colour_only(gamma=(2.0, 2.0))._colour(ends), ends)
