"""Shared preprocessing: depth inpainting, normalisation and flip; RGB normalisation."""

from __future__ import annotations

import numpy as np
import pytest

from service.perception.preprocess import (
    RGB_MEAN,
    RGB_STD,
    DepthRange,
    DepthUnusableError,
    depth_png_to_metres,
    invalid_depth_mask,
    normalize_rgb,
    preprocess_depth,
)


def ramp_depth(h: int = 60, w: int = 80) -> np.ndarray:
    """A plane tilting from 0.8 m (left) to 1.0 m (right)."""
    return np.tile(np.linspace(0.8, 1.0, w, dtype=np.float32), (h, 1))


def test_flip_puts_background_at_zero_and_nearest_at_one() -> None:
    depth = np.full((40, 50), 1.0, np.float32)
    depth[10:20, 10:20] = 0.7  # an object nearer to the camera
    out = preprocess_depth(depth).normalized
    assert out[0, 0] == pytest.approx(0.0)
    assert out[15, 15] == pytest.approx(1.0)


def test_ordering_of_depths_is_kept_after_the_flip() -> None:
    depth = ramp_depth()
    out = preprocess_depth(depth).normalized
    row = out[30]
    # Nearer (smaller depth) must map to larger values: strictly decreasing along the ramp.
    assert np.all(np.diff(row) < 0)
    assert row[0] == pytest.approx(1.0) and row[-1] == pytest.approx(0.0)


@pytest.mark.parametrize("bad", [0.0, np.nan, np.inf, -1.0, 50.0])
def test_holes_are_filled_from_their_neighbours(bad: float) -> None:
    depth = ramp_depth()
    clean = preprocess_depth(depth).normalized
    holed = depth.copy()
    holed[25:32, 35:42] = bad
    result = preprocess_depth(holed)
    assert result.invalid[25:32, 35:42].all() and result.invalid.sum() == 49
    # The inpainted patch lies within the range of the surrounding ramp values.
    patch = result.normalized[25:32, 35:42]
    assert np.abs(patch - clean[25:32, 35:42]).max() < 0.05
    assert np.isfinite(result.normalized).all()


def test_almost_all_invalid_depth_is_reported_not_normalised() -> None:
    depth = np.zeros((30, 40), np.float32)
    depth[0, :10] = 1.0  # 10 of 1200 pixels valid
    with pytest.raises(DepthUnusableError, match="invalid"):
        preprocess_depth(depth, max_invalid_fraction=0.9)


def test_out_of_range_values_are_invalid() -> None:
    depth = np.array([[0.01, 0.5, 6.0, np.nan]], np.float32)
    assert invalid_depth_mask(depth, DepthRange(0.05, 5.0)).tolist() == [[True, False, True, True]]


def test_depth_png_zero_means_invalid() -> None:
    mm = np.array([[0, 1000, 1500]], np.uint16)
    m = depth_png_to_metres(mm)
    assert np.isnan(m[0, 0]) and m[0, 1] == pytest.approx(1.0) and m[0, 2] == pytest.approx(1.5)


def test_rgb_normalisation_is_channel_first_mean_std() -> None:
    rgb = np.zeros((4, 5, 3), np.uint8)
    rgb[..., 0] = 255
    x = normalize_rgb(rgb)
    assert x.shape == (3, 4, 5) and x.dtype == np.float32
    assert x[0, 0, 0] == pytest.approx((1 - RGB_MEAN[0]) / RGB_STD[0])
    assert x[1, 0, 0] == pytest.approx(-RGB_MEAN[1] / RGB_STD[1])
    with pytest.raises(ValueError):
        normalize_rgb(np.zeros((4, 5), np.uint8))
