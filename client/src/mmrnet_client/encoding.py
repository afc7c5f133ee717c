"""Images to upload bytes, and COCO RLE masks to numpy, with the standard library and numpy.

No OpenCV or Pillow: a cell's control software should not need an imaging stack to talk to
the service. RGB arrays go as PNG (zlib, filter 0), depth arrays as ``.npy`` (which the service
reads in metres for float data, in sensor units for uint16).
"""

from __future__ import annotations

import io
import struct
import zlib
from pathlib import Path
from typing import Any

import numpy as np

ImageInput = bytes | str | Path | np.ndarray


def png_rgb(rgb: np.ndarray) -> bytes:
    """uint8 [H, W, 3] -> PNG bytes."""
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"rgb must be uint8 [H, W, 3], got {rgb.dtype} {rgb.shape}")
    h, w, _ = rgb.shape
    raw = np.concatenate([np.zeros((h, 1), np.uint8), rgb.reshape(h, w * 3)], axis=1)

    def chunk(kind: bytes, data: bytes) -> bytes:
        body = kind + data
        return struct.pack(">I", len(data)) + body + struct.pack(">I", zlib.crc32(body))

    header = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", header)
        + chunk(b"IDAT", zlib.compress(raw.tobytes(), 3))
        + chunk(b"IEND", b"")
    )


def npy_depth(depth: np.ndarray) -> bytes:
    """[H, W] uint16 (sensor units) or float (metres) -> ``.npy`` bytes."""
    if depth.ndim != 2 or not (depth.dtype == np.uint16 or depth.dtype.kind == "f"):
        raise ValueError(f"depth must be uint16 or float [H, W], got {depth.dtype} {depth.shape}")
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(depth))
    return buf.getvalue()


def upload_bytes(image: ImageInput, part: str) -> bytes:
    """What to send for ``part`` (``rgb`` or ``depth``): file contents, bytes as they are, or
    an encoded array."""
    if isinstance(image, bytes | bytearray | memoryview):
        return bytes(image)
    if isinstance(image, str | Path):
        return Path(image).read_bytes()
    if isinstance(image, np.ndarray):
        return png_rgb(image) if part == "rgb" else npy_depth(image)
    raise TypeError(f"{part}: expected a path, bytes or a numpy array, got {type(image).__name__}")


def _counts(counts: Any) -> list[int]:
    """Run lengths of a COCO RLE: a list as it is, or the compressed string decoded as
    pycocotools does (5-bit groups with a continuation bit, deltas from two runs back)."""
    if isinstance(counts, list):
        return [int(c) for c in counts]
    text = counts.encode("ascii") if isinstance(counts, str) else bytes(counts)
    out: list[int] = []
    p, n = 0, len(text)
    while p < n:
        x, k, more = 0, 0, True
        while more:
            c = text[p] - 48
            x |= (c & 0x1F) << (5 * k)
            more = bool(c & 0x20)
            p += 1
            k += 1
            if not more and c & 0x10:
                x |= -1 << (5 * k)
        if len(out) > 2:
            x += out[-2]
        out.append(x)
    return out


def decode_rle(rle: dict[str, Any]) -> np.ndarray:
    """COCO RLE ``{"size": [h, w], "counts": ...}`` -> bool [h, w] (runs are column-major)."""
    h, w = (int(v) for v in rle["size"])
    runs = np.asarray(_counts(rle["counts"]), np.int64)
    if runs.sum() != h * w:
        raise ValueError(f"RLE runs cover {int(runs.sum())} pixels, not {h}x{w}")
    values = np.arange(len(runs)) % 2 == 1  # zeros first
    return np.repeat(values, runs).reshape(w, h).T
