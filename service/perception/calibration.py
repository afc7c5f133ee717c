"""Camera calibration for the 3D per object: pinhole intrinsics, a rigid camera-to-robot
transform, and (back-)projection. Parsing is strict and says what is wrong, so a bad value
gets a 4xx that names it (the callers add the field's name).

Conventions: camera frame with OpenCV axes (x right, y down, z forward), metres; pixel
coordinates (u, v) with integer values at pixel centres, as the intrinsics' principal point.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

INTRINSICS_KEYS = ("fx", "fy", "cx", "cy")
# Bounds that keep every 3D figure finite in float32. A focal length under a pixel is a field
# of view past 179 degrees at 640 px; above these no camera is calibrated, and a translation
# past a kilometre is a unit mistake (millimetres for metres), not a robot cell.
FOCAL_PX = (1.0, 1e6)
MAX_SIDE_PX = 1 << 20
MAX_TRANSLATION_M = 1e3


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels; ``width``/``height``: the image size they were calibrated
    at (None: the size they are used at)."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int | None = None
    height: int | None = None

    def at_size(self, width: int, height: int) -> Intrinsics:
        """These intrinsics for a ``width`` x ``height`` image: scaled when they were
        calibrated at another size (pixel-centre convention: ``c' = (c + 0.5) s - 0.5``)."""
        if self.width is None or self.height is None:
            return Intrinsics(self.fx, self.fy, self.cx, self.cy, width, height)
        sx, sy = width / self.width, height / self.height
        return Intrinsics(
            self.fx * sx,
            self.fy * sy,
            (self.cx + 0.5) * sx - 0.5,
            (self.cy + 0.5) * sy - 0.5,
            width,
            height,
        )

    def as_dict(self) -> dict[str, float]:
        return {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy}


def _json_or_numbers(raw: str | Any) -> Any:
    """A JSON value, or comma/space-separated numbers as a list (handy for curl -F)."""
    if not isinstance(raw, str):
        return raw
    text = raw.strip()
    if text[:1] in "[{":
        try:
            return json.loads(text)
        except json.JSONDecodeError as exc:
            raise ValueError(f"not valid JSON ({exc.msg} at character {exc.pos})") from None
    try:
        return [float(t) for t in text.replace(",", " ").split()]
    except ValueError:
        raise ValueError("expected JSON or comma-separated numbers") from None


def _finite(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(f"{name} must be a number, got {value!r}")
    try:
        number = float(value)  # an int of hundreds of digits overflows
    except OverflowError:
        raise ValueError(
            f"{name} must be finite, got an integer of {len(str(value))} digits"
        ) from None
    if not math.isfinite(number):
        raise ValueError(f"{name} must be finite, got {value}")
    return number


def _whole_pixels(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(f"{name} must be a positive whole number of pixels, got {value!r}")
    number = _finite(name, value)
    if not 1 <= number <= MAX_SIDE_PX or number != int(number):
        raise ValueError(
            f"{name} must be a whole number of pixels in [1, {MAX_SIDE_PX}], got {value!r}"
        )
    return int(number)


def parse_intrinsics(raw: str | Mapping[str, Any] | Sequence[float]) -> Intrinsics:
    """``{"fx", "fy", "cx", "cy"[, "width", "height"]}`` (JSON text or a mapping) or four
    numbers ``fx, fy, cx, cy`` -> :class:`Intrinsics`. Raises ``ValueError`` saying what is
    wrong (the caller names the field)."""
    value = _json_or_numbers(raw)
    if isinstance(value, Sequence) and not isinstance(value, str):
        if len(value) != 4:
            raise ValueError(f"expected 4 numbers fx, fy, cx, cy, got {len(value)}")
        value = dict(zip(INTRINSICS_KEYS, value, strict=True))
    if not isinstance(value, Mapping):
        raise ValueError('expected {"fx": ..., "fy": ..., "cx": ..., "cy": ...}')
    allowed = (*INTRINSICS_KEYS, "width", "height")
    unknown = sorted(set(value) - set(allowed))
    missing = [k for k in INTRINSICS_KEYS if k not in value]
    if unknown or missing:
        raise ValueError(
            (f"unknown key(s) {unknown}; " if unknown else "")
            + (f"missing {missing}; " if missing else "")
            + f"allowed: {list(allowed)}"
        )
    fx, fy, cx, cy = (_finite(k, value[k]) for k in INTRINSICS_KEYS)
    lo, hi = FOCAL_PX
    if not (lo <= fx <= hi and lo <= fy <= hi):
        raise ValueError(f"focal lengths must be in [{lo:g}, {hi:g}] pixels, got fx={fx}, fy={fy}")
    size = [value.get("width"), value.get("height")]
    if (size[0] is None) != (size[1] is None):
        raise ValueError("give both width and height (the calibrated image size) or neither")
    if size[0] is not None:
        width, height = (
            _whole_pixels(k, v) for k, v in zip(("width", "height"), size, strict=True)
        )
        return Intrinsics(fx, fy, cx, cy, width, height)
    return Intrinsics(fx, fy, cx, cy)


def check_intrinsics_for(intr: Intrinsics, width: int, height: int, tolerance: float) -> None:
    """Raise ``ValueError`` when ``intr`` cannot describe a ``width`` x ``height`` image: a
    calibrated size of another aspect ratio, or a principal point outside the image."""
    calibrated = intr.width is not None and intr.height is not None
    if calibrated and abs(intr.width * height - intr.height * width) > (
        tolerance * width * intr.height
    ):
        raise ValueError(
            f"calibrated at {intr.width}x{intr.height}, a different aspect ratio from the "
            f"{width}x{height} upload"
        )
    scaled = intr.at_size(width, height)
    if not (0 <= scaled.cx <= width - 1 and 0 <= scaled.cy <= height - 1):
        raise ValueError(
            f"principal point ({scaled.cx:.1f}, {scaled.cy:.1f}) lies outside the "
            f"{width}x{height} image (pixels of the uploaded image expected)"
        )


def parse_rigid_transform(raw: str | Sequence[Any], tol: float = 1e-3) -> np.ndarray:
    """A 4x4 rigid transform (rotation + translation in metres): JSON ``[[...] x4]`` rows, or
    16 numbers row-major. Raises ``ValueError`` unless the last row is ``0 0 0 1``, the
    rotation is orthonormal with determinant +1 (within ``tol``) and the translation is within
    ``MAX_TRANSLATION_M``."""
    value = _json_or_numbers(raw)
    try:
        m = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):  # OverflowError: an int of hundreds of digits
        raise ValueError("expected a 4x4 matrix of finite numbers") from None
    if m.shape == (16,):
        m = m.reshape(4, 4)
    if m.shape != (4, 4):
        raise ValueError(f"expected a 4x4 matrix (or 16 numbers, row-major), got shape {m.shape}")
    if not np.isfinite(m).all():
        raise ValueError("every entry must be finite")
    if not np.allclose(m[3], [0, 0, 0, 1], atol=1e-6):
        raise ValueError(f"the last row must be [0, 0, 0, 1], got {m[3].tolist()}")
    r = m[:3, :3]
    err = float(np.abs(r @ r.T - np.eye(3)).max())
    if err > tol or np.linalg.det(r) <= 0:
        raise ValueError(
            "the upper-left 3x3 must be a rotation (orthonormal, determinant +1): "
            f"max |R R^T - I| = {err:.2g}, det = {np.linalg.det(r):.3g}; scale and mirroring "
            "are not rigid"
        )
    reach = float(np.abs(m[:3, 3]).max())
    if reach > MAX_TRANSLATION_M:
        raise ValueError(
            f"the translation must be within {MAX_TRANSLATION_M:g} m on each axis (metres "
            f"expected), got {reach:g}"
        )
    return m


def backproject(u: np.ndarray, v: np.ndarray, z: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """Pixels (u, v) at depths ``z`` (along the optical axis) -> camera-frame points [..., 3]."""
    z = np.asarray(z, np.float64)
    out = np.empty((*z.shape, 3))
    out[..., 0] = (u - intr.cx) * z / intr.fx
    out[..., 1] = (v - intr.cy) * z / intr.fy
    out[..., 2] = z
    return out


def project(points: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """Camera-frame points [..., 3] (z > 0) -> pixels [..., 2]."""
    z = points[..., 2]
    return np.stack(
        [intr.fx * points[..., 0] / z + intr.cx, intr.fy * points[..., 1] / z + intr.cy], -1
    )


def transform_points(t: np.ndarray, points: np.ndarray) -> np.ndarray:
    """A 4x4 transform applied to points [..., 3]."""
    return points @ t[:3, :3].T + t[:3, 3]
