"""Decoding uploads into arrays, with the size checks done on the header before the full decode.

RGB: PNG or JPEG, 8-bit, 3 channels (an alpha channel is dropped); colour JPEGs are decoded
by simplejpeg, everything else by OpenCV. Depth: 16-bit PNG in sensor units (millimetres by
default), ``.npy`` float in metres, or a float TIFF in metres (16-bit TIFF is read like the
PNG). Every failure raises an ``InputError`` whose ``code`` names the problem
(``rgb_corrupt``, ``depth_wrong_bit_depth``, ...).
"""

from __future__ import annotations

import io
import struct

import cv2
import numpy as np
import simplejpeg

from service.contract import Modality
from service.dataplane.errors import (
    CorruptInputError,
    InputTooLargeError,
    UnsupportedFormatError,
    UnusableInputError,
)

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
JPEG_MAGIC = b"\xff\xd8\xff"
NPY_MAGIC = b"\x93NUMPY"
TIFF_MAGICS = (b"II*\x00", b"MM\x00*")
NPY_KINDS = "buif"  # numeric dtypes; decode_depth then takes uint16 and float


def sniff(data: bytes) -> str | None:
    """The format from the magic bytes: ``png``, ``jpeg``, ``npy``, ``tiff`` or None."""
    if data.startswith(PNG_MAGIC):
        return "png"
    if data.startswith(JPEG_MAGIC):
        return "jpeg"
    if data.startswith(NPY_MAGIC):
        return "npy"
    if data[:4] in TIFF_MAGICS:
        return "tiff"
    return None


def _png_header(data: bytes, part: str) -> tuple[int, int, int, int]:
    """(width, height, bit depth, colour type) from the IHDR chunk."""
    if len(data) < 33 or data[12:16] != b"IHDR":
        raise CorruptInputError(
            f"{part}: truncated or malformed PNG header", code=f"{part}_corrupt"
        )
    width, height, bit_depth, colour = struct.unpack(">IIBB", data[16:26])
    return width, height, bit_depth, colour


def _jpeg_size(data: bytes, part: str) -> tuple[int, int]:
    """(width, height) from the first SOF marker."""
    i, n = 2, len(data)
    while i + 9 < n:
        if data[i] != 0xFF:
            i += 1
            continue
        marker = data[i + 1]
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7 or marker == 0xFF:
            i += 1 if marker == 0xFF else 2
            continue
        (length,) = struct.unpack(">H", data[i + 2 : i + 4])
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            height, width = struct.unpack(">HH", data[i + 5 : i + 9])
            return width, height
        i += 2 + length
    raise CorruptInputError(
        f"{part}: JPEG without a frame header (truncated?)", code=f"{part}_corrupt"
    )


def _tiff_size(data: bytes, part: str) -> tuple[int, int]:
    """(width, height) from the first IFD of a classic TIFF."""
    try:
        bo = "<" if data[:2] == b"II" else ">"
        (ifd,) = struct.unpack(bo + "I", data[4:8])
        (count,) = struct.unpack(bo + "H", data[ifd : ifd + 2])
        dims: dict[int, int] = {}
        for k in range(count):
            tag, typ, _, value = struct.unpack(
                bo + "HHI4s", data[ifd + 2 + 12 * k : ifd + 14 + 12 * k]
            )
            if tag in (256, 257):
                fmt = bo + ("H" if typ == 3 else "I")
                dims[tag] = struct.unpack(fmt, value[: struct.calcsize(fmt)])[0]
        return dims[256], dims[257]
    except (struct.error, KeyError, IndexError) as exc:
        raise CorruptInputError(
            f"{part}: truncated or malformed TIFF header", code=f"{part}_corrupt"
        ) from exc


def _check_pixels(width: int, height: int, max_pixels: int, part: str) -> None:
    if width <= 0 or height <= 0:
        raise CorruptInputError(f"{part}: image has size {width}x{height}", code=f"{part}_corrupt")
    if width * height > max_pixels:
        raise InputTooLargeError(
            f"{part}: {width}x{height} = {width * height} pixels exceeds the limit of {max_pixels}",
            code="too_many_pixels",
        )


def _imdecode(data: bytes, part: str) -> np.ndarray:
    try:
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    except cv2.error as exc:  # a codec that refuses the data instead of returning None
        raise CorruptInputError(
            f"{part}: image data cannot be decoded: {exc.err}", code=f"{part}_corrupt"
        ) from exc
    if img is None:
        raise CorruptInputError(
            f"{part}: image data cannot be decoded (truncated or corrupt)", code=f"{part}_corrupt"
        )
    return img


def _check_complete_png(data: bytes, part: str) -> None:
    # libpng through OpenCV may decode a truncated file into a partly grey image; refuse it.
    if not data.rstrip(b"\x00").endswith(b"IEND\xaeB`\x82"):
        raise CorruptInputError(f"{part}: PNG is truncated (no IEND chunk)", code=f"{part}_corrupt")


def rgb_size(data: bytes, max_pixels: int) -> tuple[int, int]:
    """(width, height) of an RGB upload from its header, after the format and size checks."""
    fmt = sniff(data)
    if fmt == "png":
        width, height, bit_depth, colour = _png_header(data, Modality.RGB)
        _check_pixels(width, height, max_pixels, Modality.RGB)
        if bit_depth != 8:
            raise UnusableInputError(
                f"rgb: PNG has {bit_depth}-bit samples; 8-bit RGB is required",
                code="rgb_wrong_bit_depth",
            )
        if colour not in (2, 3, 6):  # RGB, palette, RGBA
            raise UnusableInputError(
                "rgb: PNG is greyscale; a 3-channel RGB image is required",
                code="rgb_wrong_channels",
            )
        _check_complete_png(data, Modality.RGB)
    elif fmt == "jpeg":
        width, height = _jpeg_size(data, Modality.RGB)
        _check_pixels(width, height, max_pixels, Modality.RGB)
        if not data.rstrip(b"\x00").endswith(b"\xff\xd9"):
            raise CorruptInputError("rgb: JPEG is truncated (no end marker)", code="rgb_corrupt")
    else:
        raise UnsupportedFormatError(
            "rgb: not a PNG or JPEG image" + (f" (got {fmt})" if fmt else ""),
            code="rgb_unsupported_format",
        )
    return width, height


def _decode_jpeg_rgb(data: bytes, size: tuple[int, int]) -> np.ndarray | None:
    """A clean colour (YCbCr) JPEG of ``size`` -> uint8 [H, W, 3] RGB via simplejpeg; None
    leaves the upload to OpenCV: greyscale, CMYK/YCCK, another size in libjpeg's own header
    read, and any data simplejpeg refuses (strict: libjpeg warnings too), so those keep
    OpenCV's result, code and message.

    Why: simplejpeg (libjpeg-turbo, GIL released) writes RGB directly, bit-exact with
    OpenCV's decode + BGR->RGB copy, and this takes 0.86 ms against OpenCV's 1.21 ms for the
    480x640 upload (bench/bench_decode.py)."""
    try:
        height, width, colorspace, _ = simplejpeg.decode_jpeg_header(data)
        if colorspace != "YCbCr" or (width, height) != size:
            return None
        return simplejpeg.decode_jpeg(data, "RGB")
    except ValueError as exc:
        # Scan data that ends early: OpenCV would only warn and fill the rest of the frame
        # with grey, which the model would then segment as if it were the scene.
        if "premature end" in str(exc).lower():
            raise CorruptInputError(
                f"rgb: JPEG is truncated ({exc})", code=f"{Modality.RGB}_corrupt"
            ) from None
        return None


def decode_rgb(data: bytes, size: tuple[int, int]) -> np.ndarray:
    """PNG/JPEG bytes whose header ``rgb_size`` checked and read as ``size`` (width, height)
    -> uint8 [H, W, 3] RGB."""
    if sniff(data) == "jpeg" and (rgb := _decode_jpeg_rgb(data, size)) is not None:
        return rgb
    img = _imdecode(data, Modality.RGB)
    if img.shape[:2] != (size[1], size[0]):
        raise CorruptInputError(
            f"rgb: header says {size[0]}x{size[1]} but the image decodes to "
            f"{img.shape[1]}x{img.shape[0]}",
            code="rgb_corrupt",
        )
    if img.dtype != np.uint8:
        raise UnusableInputError(
            f"rgb: decoded to {img.dtype}; 8-bit RGB is required", code="rgb_wrong_bit_depth"
        )
    if img.ndim != 3 or img.shape[2] not in (3, 4):
        raise UnusableInputError(
            "rgb: image is greyscale; a 3-channel RGB image is required", code="rgb_wrong_channels"
        )
    code = cv2.COLOR_BGRA2RGB if img.shape[2] == 4 else cv2.COLOR_BGR2RGB
    return cv2.cvtColor(img, code)


def _finite_metres(depth: np.ndarray, nonfinite_as_invalid: bool) -> np.ndarray:
    finite = np.isfinite(depth)
    if not nonfinite_as_invalid and not finite.all():
        raise UnusableInputError(
            f"depth: {int((~finite).sum())} NaN/inf values; mark invalid pixels with 0 "
            "(or set MMRNET_DEPTH_NONFINITE_AS_INVALID=true)",
            code="depth_not_finite",
        )
    with np.errstate(invalid="ignore"):
        negative = depth < 0
    if negative.any():
        raise UnusableInputError(
            f"depth: {int(negative.sum())} negative values; depth must be >= 0 (0 = invalid)",
            code="depth_negative",
        )
    return depth


def decode_depth(
    data: bytes,
    max_pixels: int,
    scale_m: float | None,
    png_scale_m: float,
    nonfinite_as_invalid: bool,
) -> np.ndarray:
    """Depth bytes -> float32 [H, W] metres (0/NaN = invalid).

    ``scale_m`` (metres per stored unit) overrides the default of the format: ``png_scale_m``
    for 16-bit images, 1.0 for float data.
    """
    fmt = sniff(data)
    if fmt == "png":
        width, height, bit_depth, colour = _png_header(data, Modality.DEPTH)
        _check_pixels(width, height, max_pixels, Modality.DEPTH)
        if bit_depth != 16 or colour != 0:
            raise UnusableInputError(
                f"depth: PNG is {bit_depth}-bit colour type {colour}; a 16-bit single-channel "
                "PNG is required",
                code="depth_wrong_bit_depth",
            )
        _check_complete_png(data, Modality.DEPTH)
        raw = _imdecode(data, Modality.DEPTH)
    elif fmt == "tiff":
        width, height = _tiff_size(data, Modality.DEPTH)
        _check_pixels(width, height, max_pixels, Modality.DEPTH)
        raw = _imdecode(data, Modality.DEPTH)
    elif fmt == "npy":
        raw = _load_npy(data, max_pixels)
    else:
        raise UnsupportedFormatError(
            "depth: not a 16-bit PNG, .npy or TIFF file" + (f" (got {fmt})" if fmt else ""),
            code="depth_unsupported_format",
        )
    if raw.ndim == 3 and raw.shape[2] == 1:
        raw = raw[:, :, 0]
    if raw.ndim != 2:
        raise UnusableInputError(
            f"depth: expected a single-channel [H, W] map, got shape {raw.shape}",
            code="depth_wrong_channels",
        )
    if raw.dtype == np.uint16:
        return raw.astype(np.float32) * np.float32(scale_m or png_scale_m)
    if raw.dtype.kind == "f":
        depth = raw.astype(np.float32) * np.float32(scale_m or 1.0)
        return _finite_metres(depth, nonfinite_as_invalid)
    raise UnusableInputError(
        f"depth: samples are {raw.dtype}; expected uint16 (PNG/TIFF) or float (metres)",
        code="depth_wrong_bit_depth",
    )


def _load_npy(data: bytes, max_pixels: int) -> np.ndarray:
    """A ``.npy`` depth map, checked from its header before any allocation: numeric, [H, W]
    or [H, W, 1], within the pixel limit, and exactly as many data bytes as the header
    declares. The array is a view of ``data`` (no copy); ``np.load`` instead allocates what
    the header asks for, and a 100-byte header can ask for terabytes."""
    buf = io.BytesIO(data)
    try:
        version = np.lib.format.read_magic(buf)
        read = (
            np.lib.format.read_array_header_1_0
            if version == (1, 0)
            else np.lib.format.read_array_header_2_0
        )
        shape, fortran_order, dtype = read(buf)
    except Exception as exc:  # numpy's parser of <= 10 kB of header text raises many kinds
        # (ValueError, SyntaxError, tokenize.TokenError, ...); each means a broken header.
        raise CorruptInputError(
            f"depth: malformed .npy header: {exc}", code="depth_corrupt"
        ) from exc
    if dtype.kind not in NPY_KINDS or dtype.hasobject or dtype.subdtype is not None:
        raise UnusableInputError(
            f"depth: .npy holds {dtype.str} values; a numeric array is required (float metres)",
            code="depth_wrong_bit_depth",
        )
    if not (len(shape) == 2 or (len(shape) == 3 and shape[2] == 1)):
        raise UnusableInputError(
            f"depth: .npy has shape {shape}; expected [H, W] (or [H, W, 1])",
            code="depth_wrong_channels",
        )
    height, width = shape[0], shape[1]
    _check_pixels(width, height, max_pixels, Modality.DEPTH)
    offset = buf.tell()
    declared, received = height * width * dtype.itemsize, len(data) - offset
    if declared != received:
        raise CorruptInputError(
            f"depth: .npy header declares {shape} {dtype.str} = {declared} data bytes but "
            f"{received} were sent (truncated or corrupt)",
            code="depth_corrupt",
        )
    flat = np.frombuffer(data, dtype=dtype, count=height * width, offset=offset)
    return flat.reshape((height, width), order="F" if fortran_order else "C")


def register_depth(depth: np.ndarray, frame: tuple[int, int], tolerance: float) -> np.ndarray:
    """Register depth to the RGB ``frame`` (width, height): equal sizes pass; the same aspect
    ratio (within ``tolerance``) resizes depth to the frame (nearest neighbour, so invalid
    pixels stay invalid and no depth is blended across object edges); anything else is a 422."""
    (wr, hr), (hd, wd) = frame, depth.shape
    if (hd, wd) == (hr, wr):
        return depth
    if abs(hr * wd - hd * wr) > tolerance * hr * wd:
        raise UnusableInputError(
            f"rgb is {wr}x{hr} but depth is {wd}x{hd}: different aspect ratios cannot be "
            "registered; upload depth at the RGB size or the same aspect ratio",
            code="size_mismatch",
        )
    return cv2.resize(depth, (wr, hr), interpolation=cv2.INTER_NEAREST)
