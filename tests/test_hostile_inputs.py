"""Issue 12 through the app (TestClient): crafted files, overlays, memory per upload, request
ids, auth of the docs and the dashboard, and what the schema says about errors."""

from __future__ import annotations

import gc
import io
import struct
import tracemalloc

import cv2
import numpy as np
import pytest
from api_helpers import files_of, npy_bytes, png_bytes

import service.dataplane.overlay as overlay_module
import service.dataplane.overlay_masks as overlay_masks


def npy_with_header(header: dict | str, payload: bytes = b"") -> bytes:
    """A .npy file with a hand-written header (numpy's writer refuses the hostile ones)."""
    text = header if isinstance(header, str) else repr(header)
    text += " " * ((-(len(text) + 11)) % 64) + "\n"
    return b"\x93NUMPY\x01\x00" + struct.pack("<H", len(text)) + text.encode("latin-1") + payload


def post(client, data: dict | None = None, **parts: bytes | None):
    return client.post("/v1/segment", files=files_of(**parts), data=data or {})


def assert_error(r, status: int, code: str) -> None:
    assert r.status_code == status, r.text
    assert r.json()["error"]["code"] == code, r.text


F4 = {"descr": "<f4", "fortran_order": False}


@pytest.mark.parametrize(
    ("depth", "status", "code"),
    [
        # Finding 2: np.load would allocate what these 100-byte headers ask for (terabytes).
        (npy_with_header({**F4, "shape": (100, 100, 1_000_000_000)}), 422, "depth_wrong_channels"),
        (
            npy_with_header({"descr": "|V1000000000", "fortran_order": False, "shape": (10, 10)}),
            422,
            "depth_wrong_bit_depth",
        ),
        (npy_with_header({**F4, "shape": (1_000_000, 1_000_000)}), 413, "too_many_pixels"),
        (npy_with_header({**F4, "shape": (48, 64)}, b"\x00" * 100), 400, "depth_corrupt"),
        (
            npy_with_header({**F4, "shape": (48, 64)}, b"\x00" * (48 * 64 * 4 + 8)),
            400,
            "depth_corrupt",
        ),
        (
            npy_with_header({**F4, "shape": (3072,)}, b"\x00" * 3072 * 4),
            422,
            "depth_wrong_channels",
        ),
        (npy_with_header({**F4, "shape": (-48, 64)}), 400, "depth_corrupt"),
        (npy_with_header("{'descr': '<f4', 'shape': (48, 64), "), 400, "depth_corrupt"),
        (
            npy_with_header({"descr": "<c8", "fortran_order": False, "shape": (48, 64)}),
            422,
            "depth_wrong_bit_depth",
        ),
        (
            npy_with_header({"descr": [("a", "<f4")], "fortran_order": False, "shape": (4, 4)}),
            422,
            "depth_wrong_bit_depth",
        ),
    ],
    ids=[
        "huge-3d",
        "huge-void-dtype",
        "huge-2d",
        "short-data",
        "extra-data",
        "1d",
        "negative-dim",
        "broken-header",
        "complex",
        "structured",
    ],
)
def test_crafted_npy_depth_is_a_4xx(client, depth: bytes, status: int, code: str) -> None:
    assert_error(post(client, depth=depth), status, code)


def test_npy_layouts_that_are_fine(client, scene) -> None:
    """[H, W] float (C or Fortran order, either byte order) and [H, W, 1] are depth maps."""
    metres = scene[1].astype(np.float32) / 1000
    reference = post(client, depth=npy_bytes(metres)).json()
    assert reference["mode"] == "depth_only" and reference["objects"]
    for variant in (np.asfortranarray(metres), metres.astype(">f4"), metres[:, :, None]):
        body = post(client, depth=npy_bytes(variant)).json()
        assert [o["box"] for o in body["objects"]] == [o["box"] for o in reference["objects"]]


def test_memory_error_is_a_503_not_a_500(client, scene_files, monkeypatch) -> None:
    """Finding 2: a MemoryError anywhere in a request is answered 503 + Retry-After."""

    def no_memory(*_: object, **__: object) -> None:
        raise MemoryError("simulated")

    monkeypatch.setattr("service.dataplane.inputs.decode_depth", no_memory)
    r = post(client, **scene_files)
    assert_error(r, 503, "out_of_memory")
    assert r.headers["retry-after"]


def png_size(data: bytes) -> tuple[int, int]:
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    return img.shape[1], img.shape[0]


def test_overlays_are_drawn_at_a_capped_size(make_client, scene, scene_files) -> None:
    """Finding 3: both overlay paths draw at most ``overlay_max_side`` on the longer side."""
    c = make_client(overlay_max_side=160)
    h, w = scene[0].shape[:2]
    r = c.post("/v1/segment/overlay", files=files_of(**scene_files))
    assert r.status_code == 200
    expected = (160, round(h * 160 / w)) if w >= h else (round(w * 160 / h), 160)
    assert png_size(r.content) == expected
    rid = post(c, **scene_files).json()["request_id"]
    assert png_size(c.get(f"/v1/requests/{rid}/overlay.png").content) == expected
    # (Uploads within the cap keep their size: test_api_segment.py::test_overlay_png.)


def test_stored_overlay_renders_inside_the_limiter(client, scene_files) -> None:
    """Finding 3: GET .../overlay.png takes its turn in the limiter (503 when it is full)."""
    rid = post(client, **scene_files).json()["request_id"]
    limiter = client.app.state.mmrnet.limiter
    held = limiter.capacity
    for _ in range(held):  # every slot and queue place busy, as slow requests would hold them
        limiter.admit()
    try:
        r = client.get(f"/v1/requests/{rid}/overlay.png")
        assert_error(r, 503, "queue_full")
    finally:
        for _ in range(held):
            limiter.leave()
    assert client.get(f"/v1/requests/{rid}/overlay.png").status_code == 200


def test_stored_overlay_is_rendered_once(client, scene_files, monkeypatch) -> None:
    """Finding 3: the stored overlay is rendered once and then served from the cache; the
    overlay a POST already drew is not drawn again."""
    calls = []
    real = overlay_module.render_result

    def counting(*args: object, **kwargs: object) -> bytes:
        calls.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(overlay_module, "render_result", counting)
    c = client
    rid = post(c, **scene_files).json()["request_id"]
    first = c.get(f"/v1/requests/{rid}/overlay.png")
    second = c.get(f"/v1/requests/{rid}/overlay.png")
    assert first.status_code == second.status_code == 200
    assert first.content == second.content
    assert len(calls) == 1
    posted = c.post("/v1/segment/overlay", files=files_of(**scene_files))
    stored_id = posted.headers["x-mmrnet-request-id"]
    assert c.get(f"/v1/requests/{stored_id}/overlay.png").content == posted.content
    assert len(calls) == 1


def test_upload_is_not_copied_in_memory(client) -> None:
    """Finding 6: the service holds an upload about once (it streams into the form parser,
    file parts spool to disk past 1 MiB), not 2.7 times as when it read the body whole,
    copied it and parsed the copy. Measured with tracemalloc over one request whose 8 MiB
    part is refused as soon as it is read; the client's own copies are part of the budget."""
    junk = b"not an image " + bytes(8 * 1024 * 1024)
    files = files_of(rgb=junk)
    gc.collect()
    tracemalloc.start()
    try:
        base = tracemalloc.get_traced_memory()[0]
        r = client.post("/v1/segment", files=files)
        peak = tracemalloc.get_traced_memory()[1] - base
    finally:
        tracemalloc.stop()
    assert_error(r, 415, "rgb_unsupported_format")
    # httpx builds the body once (1x) and the TestClient hands it over in one piece (1x);
    # the service's part adds 1x: 3x in all. The old path added 3x more.
    assert peak < 3.6 * len(junk), f"peak {peak / len(junk):.2f}x the upload"


def test_reused_request_id_never_overwrites_another_request(client, scene_files) -> None:
    """Finding 8: a client id is echoed, but a second request with the same id gets its own
    entry in the window instead of replacing the first one's."""
    rid = "cell-7-pick-1"
    first = client.post("/v1/segment", files=files_of(**scene_files), headers={"X-Request-Id": rid})
    second = client.post(
        "/v1/segment", files=files_of(rgb=scene_files["rgb"]), headers={"X-Request-Id": rid}
    )
    assert first.headers["x-request-id"] == second.headers["x-request-id"] == rid
    assert first.json()["request_id"] == rid
    other = second.json()["request_id"]
    assert other != rid and other.startswith(rid + ".")
    assert client.get(f"/v1/requests/{rid}").json()["mode"] == "fused"  # still the first
    assert client.get(f"/v1/requests/{other}").json()["mode"] == "rgb_only"


def test_docs_and_schema_need_the_key(make_client) -> None:
    """Finding 7: with MMRNET_API_KEY set, /docs, /redoc and /openapi.json need it too."""
    c = make_client(api_key="s3cret")
    for path in ("/docs", "/redoc", "/openapi.json"):
        assert_error(c.get(path), 401, "unauthorized")
        assert c.get(path, headers={"X-API-Key": "s3cret"}).status_code == 200, path
    assert "/v1/segment" in c.get("/openapi.json", headers={"X-API-Key": "s3cret"}).json()["paths"]


def test_docs_are_open_without_a_key(client) -> None:
    assert client.get("/openapi.json").status_code == 200
    assert client.get("/docs").status_code == 200
    assert client.get("/redoc").status_code == 200


def test_dashboard_opens_in_a_browser_with_a_key(make_client) -> None:
    """Finding 7: a browser cannot add a header to a typed URL: the page and its scripts
    open without the key, the data behind them does not."""
    c = make_client(api_key="s3cret")
    assert c.get("/dashboard").status_code == 200
    assert c.get("/dashboard/static/app.js").status_code == 200
    js = c.get("/dashboard/static/api.js").text
    assert "sessionStorage" in js and "X-API-Key" in js
    assert_error(c.get("/v1/requests"), 401, "unauthorized")


def test_schema_documents_errors(client) -> None:
    """Finding 8: the schema lists the 404s of the request-window endpoints, and says why a
    schema-valid upload can still be a 422 (a 1x1 greyscale PNG)."""
    schema = client.get("/openapi.json").json()
    paths = schema["paths"]
    for path in ("/v1/requests/{request_id}", "/v1/requests/{request_id}/overlay.png"):
        assert "404" in paths[path]["get"]["responses"], path
    for path in ("/v1/segment", "/v1/segment/overlay"):
        responses = paths[path]["post"]["responses"]
        assert {"400", "408", "413", "415", "422", "503", "504"} <= set(responses)
        assert "rgb_wrong_channels" in responses["422"]["description"]
    grey = png_bytes(np.full((1, 1), 128, np.uint8))
    assert_error(post(client, rgb=grey), 422, "rgb_wrong_channels")


def test_npy_helper_writes_what_numpy_reads() -> None:
    """The hand-written header above is a real .npy header (so the cases test the checks,
    not a broken helper)."""
    arr = np.arange(12, dtype=np.float32).reshape(3, 4)
    np.testing.assert_array_equal(
        np.load(io.BytesIO(npy_with_header({**F4, "shape": (3, 4)}, arr.tobytes()))), arr
    )


@pytest.mark.parametrize(("height", "width"), [(240, 320), (37, 53)])
def test_overlay_box_decode_matches_pycocotools(height: int, width: int) -> None:
    """Finding 3: the overlay expands each mask only inside its box (its cost then follows
    the box, not the upload); what it expands equals pycocotools' full decode there."""
    from pycocotools import mask as mask_utils

    from service.perception.masks import encode_rle, rle_for_pycocotools

    rng = np.random.default_rng(0)
    masks = np.zeros((12, height, width), np.uint8)
    for k in range(12):
        for _ in range(3):
            centre = (int(rng.integers(0, width)), int(rng.integers(0, height)))
            axes = (int(rng.integers(1, width // 3 + 2)), int(rng.integers(1, height // 3 + 2)))
            cv2.ellipse(masks[k], centre, axes, int(rng.integers(0, 180)), 0, 360, 1, -1)
    masks[1], masks[2, :, -1], masks[3] = 1, 1, 0  # full, last column only, empty
    masks[3, 0, 0] = 1  # one pixel
    for rle in encode_rle(masks):
        full = mask_utils.decode(rle_for_pycocotools(rle))
        x, y, w, h = (int(v) for v in mask_utils.toBbox(rle_for_pycocotools(rle)))
        box = overlay_masks.decode_box(rle, x, y, w, h)
        np.testing.assert_array_equal(box, full[y : y + h, x : x + w])
        np.testing.assert_array_equal(overlay_masks.decode_box(rle, 0, 0, width, height), full)
