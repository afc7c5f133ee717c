"""Colour JPEG uploads decode through simplejpeg; everything it does not take keeps OpenCV's
result, error code and message (bench/bench_decode.py has the timings)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import simplejpeg
from api_helpers import files_of, synthetic_scene

import service.dataplane.decode as decode
from service.dataplane.errors import InputError

RGB = synthetic_scene(96, 128)[0]
BGR = cv2.cvtColor(RGB, cv2.COLOR_RGB2BGR)


def cv_jpeg(img: np.ndarray, *params: int) -> bytes:
    return cv2.imencode(".jpg", img, list(params))[1].tobytes()


def with_exif_orientation(jpeg: bytes, orientation: int) -> bytes:
    """``jpeg`` with an APP1 Exif segment whose one IFD entry is Orientation."""
    ifd = b"\x01\x00" + b"\x12\x01\x03\x00\x01\x00\x00\x00" + bytes([orientation, 0, 0, 0])
    exif = b"Exif\x00\x00" + b"II*\x00\x08\x00\x00\x00" + ifd + bytes(4)
    return jpeg[:2] + b"\xff\xe1" + (len(exif) + 2).to_bytes(2, "big") + exif + jpeg[2:]


def _garbage_in_scan(d: bytearray) -> bytes:
    at = d.index(b"\xff\xda") + 40
    d[at : at + 160] = bytes(range(160))  # libjpeg warns ("extraneous bytes") and goes on
    return bytes(d)


def _bad_huffman_table(d: bytearray) -> bytes:
    at = d.index(b"\xff\xc4") + 5
    d[at : at + 20] = b"\xff" * 20
    return bytes(d)


def _no_scan(d: bytearray) -> bytes:
    return bytes(d[: d.index(b"\xff\xda")]) + b"\xff\xd9"


def _cut_scan(d: bytearray) -> bytes:
    return bytes(d[: len(d) // 2]) + b"\xff\xd9"  # end marker intact, half the scan gone


def _sof_height_doubled(d: bytearray) -> bytes:
    at = d.index(b"\xff\xc0") + 5
    d[at : at + 2] = (2 * RGB.shape[0]).to_bytes(2, "big")
    return bytes(d)


BASE = cv_jpeg(BGR)

# Colour JPEGs that take the simplejpeg path: every chroma subsampling, progressive, restart
# markers, optimised Huffman tables, an odd size, quality 100, an Exif orientation (ignored,
# as OpenCV's IMREAD_UNCHANGED ignores it).
FAST = {
    **{
        f"subsampling-{s}": simplejpeg.encode_jpeg(RGB, 90, "RGB", s)
        for s in ("444", "422", "420", "440", "411")
    },
    "opencv-default": BASE,
    "progressive": cv_jpeg(BGR, cv2.IMWRITE_JPEG_PROGRESSIVE, 1),
    "restart-markers": cv_jpeg(BGR, cv2.IMWRITE_JPEG_RST_INTERVAL, 4),
    "optimized": cv_jpeg(BGR, cv2.IMWRITE_JPEG_OPTIMIZE, 1),
    "odd-size": cv_jpeg(BGR[:37, :53]),
    "quality-100": cv_jpeg(BGR, cv2.IMWRITE_JPEG_QUALITY, 100),
    "exif-rotated": with_exif_orientation(BASE, 6),
}

# JPEGs left to OpenCV, and what OpenCV makes of each.
FALLBACK = {
    "greyscale": cv_jpeg(BGR[:, :, 0]),  # 422 rgb_wrong_channels
    "cmyk": simplejpeg.encode_jpeg(np.dstack([RGB, RGB[:, :, :1]]), 90, "CMYK"),  # decodes
    "garbage-in-scan": _garbage_in_scan(bytearray(BASE)),  # decodes, with a libjpeg warning
    "bad-huffman-table": _bad_huffman_table(bytearray(BASE)),  # 400 rgb_corrupt
    "no-scan": _no_scan(bytearray(BASE)),  # 400 rgb_corrupt
}

# Scans that end before the frame does. OpenCV only warns and fills the rest with grey (an
# attack on the service found a 3000-byte cut served as a clean frame); they are refused.
TRUNCATED = {
    "cut-scan": _cut_scan(bytearray(BASE)),
    "sof-height-doubled": _sof_height_doubled(bytearray(BASE)),
}


def outcome(data: bytes) -> np.ndarray | tuple[str, str, str]:
    """decode_rgb's result after rgb_size's checks, or its error's class, code and message."""
    try:
        return decode.decode_rgb(data, decode.rgb_size(data, 10**8))
    except InputError as exc:
        return type(exc).__name__, exc.code, str(exc)


def opencv_only(monkeypatch: pytest.MonkeyPatch, data: bytes) -> object:
    """``outcome`` with simplejpeg refusing every JPEG, as it refuses those it leaves to OpenCV."""

    def refuse(*_: object) -> None:
        raise ValueError("simplejpeg is off for this comparison")

    with monkeypatch.context() as m:
        m.setattr(simplejpeg, "decode_jpeg_header", refuse)
        return outcome(data)


def decoded_by_simplejpeg(monkeypatch: pytest.MonkeyPatch, data: bytes) -> tuple[object, bool]:
    """``outcome``, and whether it is the image simplejpeg decoded."""
    real, decoded = simplejpeg.decode_jpeg, []

    def spy(*args: object, **kwargs: object) -> np.ndarray:
        decoded.append(real(*args, **kwargs))
        return decoded[-1]

    with monkeypatch.context() as m:
        m.setattr(simplejpeg, "decode_jpeg", spy)
        got = outcome(data)
    return got, any(got is image for image in decoded)


@pytest.mark.parametrize("name", FAST)
def test_colour_jpeg_is_bit_exact_with_opencv(name: str, monkeypatch) -> None:
    fast, by_simplejpeg = decoded_by_simplejpeg(monkeypatch, FAST[name])
    assert by_simplejpeg, "took the OpenCV path"
    expected = opencv_only(monkeypatch, FAST[name])
    assert isinstance(fast, np.ndarray) and isinstance(expected, np.ndarray)
    assert fast.dtype == expected.dtype == np.uint8 and fast.shape == expected.shape
    np.testing.assert_array_equal(fast, expected)


def test_rgb_order_is_kept() -> None:
    red = np.zeros((16, 16, 3), np.uint8)
    red[..., 0] = 255
    img = outcome(cv_jpeg(cv2.cvtColor(red, cv2.COLOR_RGB2BGR), cv2.IMWRITE_JPEG_QUALITY, 100))
    assert isinstance(img, np.ndarray) and img[..., 0].min() > 240 and img[..., 2].max() < 15


@pytest.mark.parametrize("name", FALLBACK)
def test_other_jpegs_keep_opencvs_result_code_and_message(name: str, monkeypatch) -> None:
    got, by_simplejpeg = decoded_by_simplejpeg(monkeypatch, FALLBACK[name])
    assert not by_simplejpeg
    expected = opencv_only(monkeypatch, FALLBACK[name])
    if isinstance(expected, np.ndarray):
        assert isinstance(got, np.ndarray)
        np.testing.assert_array_equal(got, expected)
    else:
        assert got == expected


@pytest.mark.parametrize("name", TRUNCATED)
def test_jpeg_whose_scan_ends_early_is_refused(name: str, monkeypatch) -> None:
    assert isinstance(opencv_only(monkeypatch, TRUNCATED[name]), np.ndarray)  # OpenCV takes it
    kind, code, message = outcome(TRUNCATED[name])
    assert (kind, code) == ("CorruptInputError", "rgb_corrupt") and "truncated" in message


def test_size_checks_run_before_the_decode(make_client, monkeypatch) -> None:
    """The pixel limit and the truncation check read the header: simplejpeg never sees such
    an upload (a decode here would raise, and answer 500)."""

    def no_decode(*_: object, **__: object) -> None:
        raise AssertionError("decoded")

    monkeypatch.setattr(simplejpeg, "decode_jpeg", no_decode)
    r = make_client(max_pixels=96 * 128 - 1).post("/v1/segment", files=files_of(rgb=BASE))
    assert r.status_code == 413 and r.json()["error"]["code"] == "too_many_pixels", r.text
    r = make_client().post("/v1/segment", files=files_of(rgb=BASE[:-100]))
    assert r.status_code == 400 and r.json()["error"]["code"] == "rgb_corrupt", r.text


@pytest.mark.parametrize(
    ("rgb", "status", "code"),
    [
        (FALLBACK["bad-huffman-table"], 400, "rgb_corrupt"),
        (FALLBACK["no-scan"], 400, "rgb_corrupt"),
        (BASE[: len(BASE) // 2], 400, "rgb_corrupt"),
        (TRUNCATED["cut-scan"], 400, "rgb_corrupt"),
        (FALLBACK["greyscale"], 422, "rgb_wrong_channels"),
    ],
    ids=["bad-huffman-table", "no-scan", "truncated", "scan-cut-end-marker-kept", "greyscale"],
)
def test_bad_jpeg_upload_is_a_4xx(client, rgb: bytes, status: int, code: str) -> None:
    r = client.post("/v1/segment", files=files_of(rgb=rgb))
    assert r.status_code == status, r.text
    assert r.json()["error"]["code"] == code


def test_colour_jpeg_upload_is_served(client) -> None:
    r = client.post("/v1/segment", files=files_of(rgb=FAST["opencv-default"]))
    assert r.status_code == 200, r.text
    assert r.json()["mode"] == "rgb_only"
