"""Letterboxing: an image of any aspect ratio into the model input and back, one geometry.

The image is scaled uniformly (its aspect ratio kept) to fit the model input and centred in
it; the rest is padding: black RGB and invalid depth, what training's zoom-out augmentation
leaves at the borders too, so the model has seen such borders. ``Letterbox`` is the geometry of
one image size: ``apply`` is the forward map (the inputs of training and serving), ``to_content``
with ``scale`` and ``content`` the inverse (boxes and masks back to image pixels, maps at model
resolution cropped to the image). An image whose aspect ratio is the model's (up to the
rounding of a pixel) has no padding: both directions are then plain resizes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

# What a model of dynamic input size is fed: the upload at its own aspect ratio, its short
# side at the model's, padded to a multiple of this (the trunks' stride is 16; their
# TensorFlow-style "same" padding needs even sizes down to it).
INPUT_STRIDE = 16
# A long side past this many short sides is letterboxed (an extreme strip would otherwise make
# an input of millions of pixels).
MAX_ASPECT = 2.5

# Depth padding, in metres: invalid, so preprocess_depth inpaints it as it does the
# augmentation's NaN borders (and does not count it against the sensor, see ``region``).
DEPTH_PAD_M = float("nan")


def resize(img: np.ndarray, width: int, height: int, nearest: bool = False) -> np.ndarray:
    """``img`` at ``width`` x ``height`` (area when shrinking, linear or nearest otherwise)."""
    if img.shape[1] == width and img.shape[0] == height:
        return img
    shrink = img.shape[1] > width
    interp = cv2.INTER_NEAREST if nearest else (cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
    return cv2.resize(img, (width, height), interpolation=interp)


@dataclass(frozen=True)
class Letterbox:
    """A ``width`` x ``height`` image in an ``input_width`` x ``input_height`` model input: at
    ``content_width`` x ``content_height``, its top-left corner at (``left``, ``top``)."""

    width: int
    height: int
    input_width: int
    input_height: int
    content_width: int
    content_height: int
    left: int
    top: int

    @classmethod
    def fit(cls, width: int, height: int, input_width: int, input_height: int) -> Letterbox:
        """The largest uniform scaling of the image that fits the input, centred."""
        scale = min(input_width / width, input_height / height)
        cw = min(input_width, max(1, round(width * scale)))
        ch = min(input_height, max(1, round(height * scale)))
        return cls(
            width, height, input_width, input_height, cw, ch,
            (input_width - cw) // 2, (input_height - ch) // 2,
        )  # fmt: skip

    @classmethod
    def at_short_side(
        cls, width: int, height: int, short_side: int, stride: int = INPUT_STRIDE
    ) -> Letterbox:
        """The image at its own aspect ratio, its short side ``short_side`` (its long side at
        most ``MAX_ASPECT`` times that), in an input padded up to a multiple of ``stride`` at
        the bottom and right: what a model of dynamic input size is fed. Padding after the
        image keeps it on the network's grid from its first pixel, so a wider frame of the same
        scene gives the same features where they overlap (centred, a 2 px shift of a 16:9
        frame moved the sample scene's masks to a mean IoU of 0.84 with the 4:3 answer's)."""
        scale = min(short_side / min(width, height), MAX_ASPECT * short_side / max(width, height))
        cw, ch = max(1, round(width * scale)), max(1, round(height * scale))
        iw, ih = -(-cw // stride) * stride, -(-ch // stride) * stride
        return cls(width, height, iw, ih, cw, ch, 0, 0)

    @property
    def padded(self) -> bool:
        return (self.content_width, self.content_height) != (self.input_width, self.input_height)

    @property
    def scale(self) -> tuple[float, float]:
        """(sy, sx): image pixels per model-input pixel of the content (equal up to the
        rounding of the content to whole pixels; exactly the inverse of ``apply``'s resize)."""
        return self.height / self.content_height, self.width / self.content_width

    @property
    def region(self) -> tuple[slice, slice]:
        """(rows, columns) of the model input that the image covers."""
        return (
            slice(self.top, self.top + self.content_height),
            slice(self.left, self.left + self.content_width),
        )

    def apply(self, img: np.ndarray, pad: float, nearest: bool = False) -> np.ndarray:
        """[H, W, ...] ``img`` at the image size -> at the model input size: resized to the
        content (``resize``) and padded with ``pad`` (every channel)."""
        small = resize(img, self.content_width, self.content_height, nearest)
        if not self.padded:
            return small
        out = np.full((self.input_height, self.input_width, *img.shape[2:]), pad, img.dtype)
        out[self.region] = small
        return out

    def to_content(self, boxes: np.ndarray) -> np.ndarray:
        """xyxy boxes [N, 4] in model-input pixels -> relative to the content (the padding's
        offset removed); times ``scale`` they are image pixels."""
        if not self.padded:
            return boxes
        offset = np.array([self.left, self.top, self.left, self.top], boxes.dtype)
        return boxes - offset

    def content(self, a: np.ndarray, channels_first: bool = False) -> np.ndarray:
        """The part of a map over the model input, at its resolution or coarser (the gate
        weights, stride 8), that covers the image: the padding cropped off, cells partly over
        the image kept. ``a`` is [h, w, ...] (an image), or [C, h, w] if ``channels_first``."""
        if not self.padded:
            return a
        h, w = a.shape[1:3] if channels_first else a.shape[:2]
        fy, fx = h / self.input_height, w / self.input_width
        rows = slice(math.floor(self.top * fy), math.ceil((self.top + self.content_height) * fy))
        cols = slice(math.floor(self.left * fx), math.ceil((self.left + self.content_width) * fx))
        return a[:, rows, cols] if channels_first else a[rows, cols]
