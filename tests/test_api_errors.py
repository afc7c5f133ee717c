"""Every class of bad input answers a 4xx JSON error naming the problem: never 500, never hang."""

from __future__ import annotations

import logging
import struct
import zlib
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest
from api_helpers import files_of, npy_bytes, png_bytes
from test_hostile_http import loopback_server, settings_for

from service.api.errors import OverloadedError, ServiceError, UnprocessableInputError, http_status
from service.contract import Modality
from service.dataplane.errors import (
    CorruptInputError,
    DataplaneError,
    InputTooLargeError,
    NoUsableModalityError,
    UnsupportedFormatError,
    UnusableInputError,
)
from service.perception.sensor_health import Health


def assert_error(r, status: int, code: str) -> dict:
    assert r.status_code == status, r.text
    err = r.json()["error"]
    assert err["code"] == code, err
    assert err["message"]
    return err


def post(client, data: dict | None = None, **parts):
    return client.post("/v1/segment", files=files_of(**parts), data=data or {})


def png_claiming(width: int, height: int) -> bytes:
    """A tiny PNG whose header claims a huge image (a decompression bomb's signature)."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    chunk = b"IHDR" + ihdr
    out = b"\x89PNG\r\n\x1a\n" + struct.pack(">I", 13) + chunk
    out += struct.pack(">I", zlib.crc32(chunk))
    idat = zlib.compress(b"\x00" * 64)
    out += (
        struct.pack(">I", len(idat))
        + b"IDAT"
        + idat
        + struct.pack(">I", zlib.crc32(b"IDAT" + idat))
    )
    return out + struct.pack(">I", 0) + b"IEND" + struct.pack(">I", zlib.crc32(b"IEND"))


@pytest.mark.parametrize(
    ("make", "status", "code"),
    [
        (lambda s, f: {"rgb": b"hello, not an image"}, 415, "rgb_unsupported_format"),
        (lambda s, f: {"rgb": f["rgb"][: len(f["rgb"]) // 2]}, 400, "rgb_corrupt"),
        (lambda s, f: {"rgb": f["rgb"][:20]}, 400, "rgb_corrupt"),
        (lambda s, f: {"rgb": png_bytes(s[0].astype(np.uint16) * 257)}, 422, "rgb_wrong_bit_depth"),
        (lambda s, f: {"rgb": png_bytes(s[0][:, :, 0])}, 422, "rgb_wrong_channels"),
        (lambda s, f: {"rgb": b""}, 400, "rgb_empty"),
        (lambda s, f: {"depth": b"%PDF-1.4 nope"}, 415, "depth_unsupported_format"),
        (
            lambda s, f: {"depth": png_bytes((s[1] // 8).astype(np.uint8))},
            422,
            "depth_wrong_bit_depth",
        ),
        (lambda s, f: {"depth": f["rgb"]}, 422, "depth_wrong_bit_depth"),
        (lambda s, f: {"depth": f["depth"][:-100]}, 400, "depth_corrupt"),
        (
            lambda s, f: {"depth": npy_bytes(np.full((48, 64), np.nan, np.float32))},
            422,
            "depth_not_finite",
        ),
        (lambda s, f: {"depth": npy_bytes(-np.ones((48, 64), np.float32))}, 422, "depth_negative"),
        (
            lambda s, f: {"depth": npy_bytes(np.ones((2, 48, 64), np.float32))},
            422,
            "depth_wrong_channels",
        ),
        (
            lambda s, f: {"depth": npy_bytes(np.ones((48, 64), np.int32))},
            422,
            "depth_wrong_bit_depth",
        ),
        (
            lambda s, f: {"depth": npy_bytes(np.ones((48, 64), np.float32))[:-50]},
            400,
            "depth_corrupt",
        ),
        (
            lambda s, f: {"rgb": f["rgb"], "depth": png_bytes(s[1][:, : s[1].shape[1] // 2])},
            422,
            "size_mismatch",
        ),
        (lambda s, f: {"rgb": png_claiming(100_000, 100_000)}, 413, "too_many_pixels"),
    ],
)
def test_bad_upload(client, scene, scene_files, make, status, code) -> None:
    assert_error(post(client, **make(scene, scene_files)), status, code)


def test_neither_modality(client) -> None:
    r = client.post("/v1/segment", files={"score_threshold": (None, "0.5")})
    assert_error(r, 422, "no_modality")


def test_unknown_field(client, scene_files) -> None:
    err = assert_error(post(client, {"colour": "red"}, **scene_files), 422, "unknown_field")
    assert "colour" in err["message"]


def test_unknown_file_part(client, scene_files) -> None:
    r = client.post(
        "/v1/segment", files={**files_of(**scene_files), "ir": ("ir.png", b"x", "image/png")}
    )
    assert_error(r, 422, "unknown_field")


def test_duplicate_part(client, scene_files) -> None:
    r = client.post(
        "/v1/segment",
        files=[
            ("rgb", ("a.png", scene_files["rgb"], "image/png")),
            ("rgb", ("b.png", scene_files["rgb"], "image/png")),
        ],
    )
    assert_error(r, 422, "duplicate_field")


def test_file_given_as_text(client) -> None:
    r = client.post("/v1/segment", files={"rgb": (None, "abc")})
    assert_error(r, 422, "not_a_file")


def test_urlencoded_form(client) -> None:
    r = client.post("/v1/segment", data={"rgb": "abc"})
    assert_error(r, 415, "expected_multipart")


@pytest.mark.parametrize(
    "data",
    [
        {"score_threshold": "high"},
        {"mc_mask_threshold": "1.5"},
        {"mc_threshold": "1.5"},  # its deprecated name
        {"depth_scale": "0"},
        {"depth_scale": "nan"},
        {"include_unimodal": "maybe"},
    ],
)
def test_invalid_field_values(client, scene_files, data) -> None:
    assert_error(post(client, data, **scene_files), 422, "invalid_field")


@pytest.mark.parametrize(
    ("data", "code", "words"),
    [
        ({"intrinsics": '{"fx": 300, "fy": 300, "cx": 160}'}, "invalid_intrinsics", "missing"),
        ({"intrinsics": "300, 300, 900, 100"}, "invalid_intrinsics", "outside the"),
        ({"intrinsics": "fx=300"}, "invalid_intrinsics", "numbers"),
        # Were 500s: float32 overflow in the 3D step, and an int too large for a float.
        ({"intrinsics": "1e-38, 1e-38, 159.5, 119.5"}, "invalid_intrinsics", "pixels"),
        (
            {
                "intrinsics": "300, 300, 159.5, 119.5",
                "camera_to_robot": "[[1,0,0," + "9" * 400 + "],[0,1,0,0],[0,0,1,0],[0,0,0,1]]",
            },
            "invalid_camera_to_robot",
            "finite",
        ),
        (
            {"intrinsics": "300, 300, 159.5, 119.5", "camera_to_robot": "[[2,0,0,0],[0,2,0,0]]"},
            "invalid_camera_to_robot",
            "4x4",
        ),
        ({"camera_to_robot": " ".join(["1 0 0 0"] * 4)}, "invalid_camera_to_robot", "last row"),
        (
            {"camera_to_robot": "[[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]"},
            "invalid_intrinsics",
            "camera_to_robot needs camera intrinsics",
        ),
    ],
)
def test_bad_calibration_is_a_422_naming_the_field(client, scene_files, data, code, words) -> None:
    r = post(client, data, **scene_files)
    assert_error(r, 422, code)
    message = r.json()["error"]["message"]
    assert message.startswith(code.removeprefix("invalid_") + ": ") and words in message


def test_not_multipart(client, scene_files) -> None:
    r = client.post(
        "/v1/segment", content=scene_files["rgb"], headers={"content-type": "image/png"}
    )
    assert_error(r, 415, "expected_multipart")


def test_malformed_multipart(client) -> None:
    r = client.post(
        "/v1/segment",
        content=b"--x\r\nnonsense",
        headers={"content-type": "multipart/form-data; boundary=x"},
    )
    assert_error(r, 400, "malformed_multipart")


@pytest.mark.parametrize("cut", ["before_close", "mid_part"])
def test_multipart_body_cut_off_before_its_close_delimiter(client, scene_files, cut) -> None:
    """python-multipart drops an unfinished part silently: an attack found such a body
    answered 422 no_modality, as if no file had been sent."""
    body = (
        b'--XyZ\r\ncontent-disposition: form-data; name="rgb"; filename="rgb.png"\r\n'
        b"content-type: image/png\r\n\r\n" + scene_files["rgb"]
    )
    if cut == "mid_part":
        body = body[: len(body) // 2]
    r = client.post(
        "/v1/segment", content=body, headers={"content-type": "multipart/form-data; boundary=XyZ"}
    )
    assert_error(r, 400, "malformed_multipart")
    assert "--XyZ--" in r.json()["error"]["message"]
    whole = client.post(
        "/v1/segment",
        content=body + b"\r\n--XyZ--\r\n",
        headers={"content-type": "multipart/form-data; boundary=XyZ"},
    )
    assert whole.status_code == (200 if cut == "before_close" else 400), whole.text


def test_upload_too_large(make_client, scene_files) -> None:
    c = make_client(max_upload_bytes=4096)
    assert_error(post(c, **scene_files), 413, "upload_too_large")


def test_pixel_limit(make_client, scene_files) -> None:
    c = make_client(max_pixels=10_000)
    assert_error(post(c, **scene_files), 413, "too_many_pixels")


def test_jpeg_truncated(client, scene) -> None:
    _, jpg = cv2.imencode(".jpg", scene[0])
    assert_error(post(client, rgb=jpg.tobytes()[:-2000]), 400, "rgb_corrupt")


def test_nan_depth_accepted_as_holes_when_configured(make_client, scene, scene_files) -> None:
    c = make_client(depth_nonfinite_as_invalid=True)
    metres = scene[1].astype(np.float32) / 1000
    metres[metres == 0] = np.nan
    r = post(c, rgb=scene_files["rgb"], depth=npy_bytes(metres))
    assert r.status_code == 200 and r.json()["mode"] == "fused"


def test_timeout_is_504(make_client, scene_files) -> None:
    c = make_client(request_timeout_s=0.001)
    assert_error(post(c, **scene_files), 504, "timeout")


def test_unknown_route_and_method(client) -> None:
    assert_error(client.get("/v1/nope"), 404, "not_found")
    assert_error(client.get("/v1/segment"), 405, "method_not_allowed")


def test_both_parts_bad_names_rgb_first(client) -> None:
    """RGB and depth are decoded side by side; the error is still the one a sequential decode
    would raise first, whichever thread finishes first."""
    r = post(client, rgb=b"not an image", depth=b"\x00" * 64)
    assert_error(r, 415, "rgb_unsupported_format")
    r = post(client, rgb=png_claiming(64, 48)[:40], depth=b"junk")
    assert_error(r, 400, "rgb_corrupt")


def test_rgb_errors_found_while_decoding_still_come_first(client) -> None:
    """Errors only the full decode finds (in the RGB thread) beat the depth thread's errors."""
    img = (np.random.default_rng(0).random((48, 64, 3)) * 255).astype(np.uint8)
    grey_jpeg = cv2.imencode(".jpg", img[:, :, 0])[1].tobytes()
    assert_error(post(client, rgb=grey_jpeg, depth=b"junk"), 422, "rgb_wrong_channels")
    corrupt = bytearray(png_bytes(img))
    at = corrupt.index(b"IDAT") + 40
    corrupt[at : at + 30] = bytes(30)  # the IDAT CRC no longer matches; header and IEND intact
    other_aspect = png_bytes(np.full((40, 40), 800, np.uint16))
    assert_error(post(client, rgb=bytes(corrupt), depth=other_aspect), 400, "rgb_corrupt")


@pytest.mark.parametrize(
    ("error", "status"),
    [
        (CorruptInputError("x", code="rgb_corrupt"), 400),
        (InputTooLargeError("x"), 413),
        (UnsupportedFormatError("x", code="depth_unsupported_format"), 415),
        (UnusableInputError("x", code="size_mismatch"), 422),
        (NoUsableModalityError({Modality.RGB: Health.missing(Modality.RGB)}), 422),
        (DataplaneError("x"), 400),
        (UnprocessableInputError("x", code="unknown_field"), 422),
        (OverloadedError("x", code="queue_full"), 503),
    ],
)
def test_one_table_maps_every_error_to_its_status(
    error: DataplaneError | ServiceError, status: int
) -> None:
    assert http_status(error) == status


class Records(logging.Handler):
    def __init__(self) -> None:
        super().__init__()
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)


def test_an_unhandled_error_is_answered_500_and_logged_once(tmp_path: Path) -> None:
    """A bug in a route, served by uvicorn: the error JSON, and one traceback in the log (the
    server logged a second one when the error went on up to it)."""

    def bug() -> None:
        raise RuntimeError("a bug")

    seen = Records()
    loggers = [logging.getLogger(name) for name in ("mmrnet.api", "uvicorn.error")]
    with loopback_server(settings_for(tmp_path / "no-model.onnx")) as live:
        live.app.add_api_route("/bug", bug)
        for logger in loggers:  # after uvicorn configured its logging (it does not propagate)
            logger.addHandler(seen)
        try:
            r = httpx.get(f"{live.url}/bug", timeout=10)
        finally:
            for logger in loggers:
                logger.removeHandler(seen)
    assert_error(r, 500, "internal_error")
    assert "a bug" not in r.text  # never leaked
    tracebacks = [x for x in seen.records if x.exc_info and "a bug" in str(x.exc_info[1])]
    assert [(x.name, x.getMessage()) for x in tracebacks] == [
        ("mmrnet.api", "unhandled error on GET /bug")
    ]
