"""Sensor health checks: every fault class, with its reason."""

from __future__ import annotations

import numpy as np
import pytest

from service.perception.preprocess import DepthRange
from service.perception.sensor_health import Health, check_depth, check_rgb, rgb_sharpness

RNG = np.random.default_rng(0)


def scene_rgb() -> np.ndarray:
    return RNG.integers(30, 220, (120, 160, 3), dtype=np.uint8)


def scene_depth() -> np.ndarray:
    d = np.full((120, 160), 0.8, np.float32)
    d[30:60, 40:90] = 0.7
    return d


def test_normal_rgb_is_ok() -> None:
    h = check_rgb(scene_rgb())
    assert h.ok and h.reason is None


@pytest.mark.parametrize(
    ("frame", "reason"),
    [
        (np.zeros((120, 160, 3), np.uint8), "rgb_black"),
        (np.full((120, 160, 3), 5, np.uint8), "rgb_black"),
        (np.full((120, 160, 3), 255, np.uint8), "rgb_saturated"),
        (np.full((120, 160, 3), 128, np.uint8), "rgb_constant"),
    ],
)
def test_rgb_faults(frame: np.ndarray, reason: str) -> None:
    h = check_rgb(frame)
    assert (h.status, h.reason) == ("failed", reason)
    assert h.detail


def test_mostly_dark_but_real_scene_is_ok() -> None:
    frame = np.zeros((120, 160, 3), np.uint8)
    frame[40:80, 40:120] = RNG.integers(50, 200, (40, 80, 3), dtype=np.uint8)
    assert check_rgb(frame).ok


def test_normal_depth_is_ok() -> None:
    assert check_depth(scene_depth()).ok


@pytest.mark.parametrize(
    ("fill", "reason"),
    [(0.0, "depth_empty"), (np.nan, "depth_empty"), (9.0, "depth_empty")],
)
def test_depth_empty(fill: float, reason: str) -> None:
    h = check_depth(np.full((120, 160), fill, np.float32))
    assert (h.status, h.reason) == ("failed", reason)


def test_depth_mostly_invalid() -> None:
    d = scene_depth()
    d[:110] = 0.0  # ~92% invalid
    h = check_depth(d)
    assert h.reason == "depth_mostly_invalid"
    assert "%" in (h.detail or "")


def test_depth_constant() -> None:
    h = check_depth(np.full((120, 160), 0.9, np.float32))
    assert h.reason == "depth_constant"


def test_depth_range_from_settings_counts_as_invalid() -> None:
    assert check_depth(scene_depth(), DepthRange(1.0, 5.0)).reason == "depth_empty"


def test_missing() -> None:
    h = Health.missing("depth")
    assert (h.status, h.reason, h.ok) == ("missing", "missing", False)


def test_rgb_sharpness_falls_with_blur_and_ignores_brightness_and_contrast() -> None:
    """The sample scene: each blur lowers it, a gain and offset do not move it."""
    import cv2

    bgr = cv2.imread("tests/data/sample/rgb.png", cv2.IMREAD_COLOR)
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    sharp = rgb_sharpness(rgb)
    blurred = [rgb_sharpness(cv2.GaussianBlur(rgb, (0, 0), s)) for s in (1.0, 2.5, 4.0)]
    assert sharp > 0.5 and blurred[0] < 0.7 * sharp and blurred[2] < blurred[1] < blurred[0]
    dimmer = np.clip(0.6 * rgb.astype(np.float32) + 20, 0, 255).astype(np.uint8)
    assert rgb_sharpness(dimmer) == pytest.approx(sharp, rel=0.05)
    assert rgb_sharpness(np.full((40, 60, 3), 128, np.uint8)) == 0.0  # flat: no edges at all
