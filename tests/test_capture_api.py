"""Capture through the real app and model: a request is stored with both uploads, its response
and the model version, counted in /metrics; off by default; a bad directory never stops the
service."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

from api_helpers import files_of
from pycocotools.coco import COCO
from test_api_metrics import metric


def wait_for_images(root: Path, n: int, timeout_s: float = 30.0) -> list[dict[str, Any]]:
    """The index once it names ``n`` scenes (the writer thread is asynchronous)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        path = root / "annotations.json"
        if path.is_file():
            images = json.loads(path.read_text())["images"]
            if len(images) >= n:
                return images
        time.sleep(0.05)
    raise AssertionError(f"{n} captures not written to {root} within {timeout_s} s")


def test_capture_is_off_by_default(client) -> None:
    assert client.app.state.mmrnet.capture is None
    assert "mmrnet_captured_total{" not in client.get("/metrics").text


def test_capture_stores_the_request(make_client, scene_files, tmp_path: Path) -> None:
    root = tmp_path / "capture"
    c = make_client(capture_dir=root, capture_sample_fraction=1.0)
    body = c.post("/v1/segment", files=files_of(**scene_files), headers={"X-Request-Id": "cap-1"})
    assert body.status_code == 200
    body = body.json()
    c.post("/v1/segment", files=files_of(rgb=scene_files["rgb"]))  # one camera: not a scene
    (image,) = wait_for_images(root, 1)

    assert (root / image["file_name"]).read_bytes() == scene_files["rgb"]  # uploads as sent
    assert (root / image["depth_file_name"]).read_bytes() == scene_files["depth"]
    meta = image["capture"]
    assert meta["request_id"] == "cap-1" and meta["mode"] == "fused"
    model = c.get("/v1/model").json()
    assert meta["model"] == {k: model[k] for k in ("name", "version", "variant")}
    stored = json.loads((root / meta["response_file"]).read_text())
    assert stored["request_id"] == "cap-1"
    assert stored["objects"] == body["objects"] and stored["image_mc"] == body["image_mc"]
    assert COCO(str(root / "annotations.json")).getImgIds() == [image["id"]]

    text = c.get("/metrics").text
    assert metric(text, "mmrnet_captured_total", reason=meta["reasons"][0]) == 1
    assert metric(text, "mmrnet_captured_total") == 1
    assert metric(text, "mmrnet_capture_dropped_total", reason="incomplete") == 1


def test_selection_without_sampling(make_client, scene_files, tmp_path: Path) -> None:
    """MC threshold 1.0: every fused frame with objects has image mask MC below it."""
    root = tmp_path / "capture"
    c = make_client(
        capture_dir=root,
        capture_sample_fraction=0.0,
        capture_mc_threshold=1.0,
        capture_risk_threshold=1.0,
    )
    assert c.post("/v1/segment", files=files_of(**scene_files)).status_code == 200
    (image,) = wait_for_images(root, 1)
    assert image["capture"]["reasons"][0] == "low_mc"


def test_an_unusable_directory_leaves_capture_off(make_client, scene_files, tmp_path) -> None:
    (tmp_path / "annotations.json").write_text(json.dumps({"info": {"generator": "sim"}}))
    c = make_client(capture_dir=tmp_path, capture_sample_fraction=1.0)
    assert c.app.state.mmrnet.capture is None
    assert c.get("/readyz").status_code == 200
    assert c.post("/v1/segment", files=files_of(**scene_files)).status_code == 200
    assert json.loads((tmp_path / "annotations.json").read_text()) == {"info": {"generator": "sim"}}
