"""Health, readiness, model info, metrics, auth, overload, dashboard and the request window."""

from __future__ import annotations

import re
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np
import pytest
from api_helpers import files_of, metric


def test_health_and_ready(client) -> None:
    assert client.get("/healthz").json() == {"status": "ok"}
    r = client.get("/readyz")
    assert r.status_code == 200 and r.json()["status"] == "ready"


def test_model_info(client) -> None:
    body = client.get("/v1/model").json()
    assert {"rgb", "depth", "presence"} <= set(body["inputs"])
    assert {"fused_boxes", "rgb_masks", "depth_scores"} <= set(body["outputs"])
    assert body["input_height"] > 0 and body["ready"] is True
    assert 0 <= body["thresholds"]["score"] <= 1
    # The default policy, and the bundled risk file's operating point and frame guard.
    assert body["thresholds"]["safety_policy"] == "risk"
    assert 0 < body["thresholds"]["risk"] < 1 and 0 < body["thresholds"]["image_mc"] < 1


def test_metrics_change_as_requests_arrive(client, scene_files) -> None:
    before = client.get("/metrics").text
    client.post("/v1/segment", files=files_of(**scene_files))
    client.post("/v1/segment", files=files_of(rgb=scene_files["rgb"]))
    client.post("/v1/segment", files=files_of(rgb=b"junk"))
    after = client.get("/metrics").text
    d = lambda name, **kw: metric(after, name, **kw) - metric(before, name, **kw)  # noqa: E731
    assert d("mmrnet_requests_total", endpoint="/v1/segment", code="200") == 2
    assert d("mmrnet_requests_total", endpoint="/v1/segment", code="415") == 1
    assert d("mmrnet_segment_mode_total", mode="fused") == 1
    assert d("mmrnet_segment_mode_total", mode="rgb_only") == 1
    assert d("mmrnet_modality_unavailable_total", modality="depth", reason="missing") == 1
    assert d("mmrnet_request_duration_seconds_count", endpoint="/v1/segment") == 3
    assert d("mmrnet_stage_duration_seconds_count", stage="inference") == 2
    n_fused = d("mmrnet_objects_total", mode="fused")
    assert n_fused > 0, "the fused request found nothing: the MC counts below would be 0 == 0"
    assert d("mmrnet_object_mc_score_count", kind="mask") == n_fused
    assert d("mmrnet_image_mc_score_count", kind="box") == 1
    assert metric(after, "mmrnet_model_info") == 1
    assert metric(after, "mmrnet_requests_in_flight") >= 1  # the scrape itself


def test_latency_slo_is_a_bucket_edge(make_client) -> None:
    c = make_client(latency_slo_s=0.333)
    c.get("/healthz")
    text = c.get("/metrics").text
    assert 'mmrnet_request_duration_seconds_bucket{endpoint="/healthz",le="0.333"}' in text


def test_opencv_threads_are_set_from_the_settings(make_client) -> None:
    make_client(opencv_threads=3)  # process-wide; the lifespan restores it at shutdown
    assert cv2.getNumThreads() == 3


def test_api_key(make_client, scene_files) -> None:
    c = make_client(api_key="s3cret")
    for path in ("/v1/model", "/metrics", "/v1/requests", "/openapi.json", "/docs", "/redoc"):
        r = c.get(path)
        assert r.status_code == 401, path
        assert r.json()["error"]["code"] == "unauthorized"
    # The dashboard page holds no data: it opens in a browser and asks for the key itself.
    assert c.get("/dashboard").status_code == 200
    r = c.post("/v1/segment", files=files_of(**scene_files))
    assert r.status_code == 401
    assert c.get("/healthz").status_code == 200
    assert c.get("/readyz").status_code == 200
    assert c.get("/v1/model", headers={"X-API-Key": "wrong"}).status_code == 401
    assert c.get("/v1/model", headers={"X-API-Key": "s3cret"}).status_code == 200
    assert c.get("/metrics", headers={"Authorization": "Bearer s3cret"}).status_code == 200
    r = c.post("/v1/segment", files=files_of(**scene_files), headers={"X-API-Key": "s3cret"})
    assert r.status_code == 200


def test_full_queue_answers_503_fast(make_client, scene_files) -> None:
    c = make_client(max_concurrency=1, max_queue=1, retry_after_s=3)
    limiter = c.app.state.mmrnet.limiter
    limiter.admit()  # occupy the running slot and the queue, as two slow requests would
    limiter.admit()
    try:
        r = c.post("/v1/segment", files=files_of(**scene_files))
        assert r.status_code == 503
        assert r.headers["retry-after"] == "3"
        assert r.json()["error"]["code"] == "queue_full"
        m = c.get("/metrics").text
        assert metric(m, "mmrnet_rejected_requests_total", reason="queue_full") == 1
    finally:
        limiter.leave()
        limiter.leave()
    assert c.post("/v1/segment", files=files_of(**scene_files)).status_code == 200


def test_concurrent_burst_gets_served_or_503(make_client, scene_files) -> None:
    c = make_client(max_concurrency=1, max_queue=0)
    with ThreadPoolExecutor(6) as pool:
        codes = list(
            pool.map(
                lambda _: c.post("/v1/segment", files=files_of(**scene_files)).status_code, range(6)
            )
        )
    assert set(codes) <= {200, 503}
    assert 200 in codes


@pytest.mark.parametrize("content", [None, b"this is not an onnx model"])
def test_missing_or_corrupt_model_never_ready(
    make_client, tmp_path: Path, scene_files, content, caplog
) -> None:
    path = tmp_path / "model.onnx"
    if content is not None:
        path.write_bytes(content)
    with caplog.at_level("ERROR", logger="mmrnet.api"):
        c = make_client(model_path=path)
    assert "MODEL NOT LOADED" in caplog.text
    assert c.get("/healthz").status_code == 200
    r = c.get("/readyz")
    assert r.status_code == 503
    assert r.json()["error"]["code"] == "model_not_ready"
    assert str(path) in r.json()["error"]["message"]
    r = c.post("/v1/segment", files=files_of(**scene_files))
    assert r.status_code == 503


def test_request_window(make_client, scene, scene_files) -> None:
    c = make_client(request_window=2)
    ids = []
    for parts in (scene_files, {"rgb": scene_files["rgb"]}, scene_files):
        r = c.post("/v1/segment", files=files_of(**parts), headers={})
        ids.append(r.json()["request_id"])
    listing = c.get("/v1/requests").json()
    assert listing["window_size"] == 2 and listing["count"] == 2
    assert [e["id"] for e in listing["requests"]] == [ids[2], ids[1]]  # newest first
    s = listing["requests"][1]
    assert s["mode"] == "rgb_only" and s["image_mc"] is None
    assert s["health"]["depth"] == {"status": "missing", "reason": "missing"}
    assert {"time", "timestamp", "n_objects", "n_unsafe", "latency_ms", "endpoint"} <= set(s)
    assert c.get("/v1/requests?limit=1").json()["count"] == 1
    r = c.get(f"/v1/requests/{ids[0]}")
    assert r.status_code == 404 and r.json()["error"]["code"] == "request_not_found"

    d = c.get(f"/v1/requests/{ids[2]}").json()
    assert d["mode"] == "fused"
    gw = np.array(d["gate_weights"])
    assert gw.ndim == 3 and gw.shape[0] == 2
    np.testing.assert_allclose(gw.sum(axis=0), 1.0, atol=2e-3)
    assert d["objects"]
    for o in d["objects"]:
        assert set(o["mc"]["mask_per_modality"]) == {"rgb", "depth"}
        assert "mask" not in o
    png = c.get(f"/v1/requests/{ids[2]}/overlay.png")
    assert png.status_code == 200 and png.headers["content-type"] == "image/png"
    img = cv2.imdecode(np.frombuffer(png.content, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == scene[0].shape


def test_client_request_id_is_kept(client, scene_files) -> None:
    r = client.post(
        "/v1/segment", files=files_of(**scene_files), headers={"X-Request-Id": "pick-42"}
    )
    assert r.json()["request_id"] == "pick-42" and r.headers["x-request-id"] == "pick-42"
    assert client.get("/v1/requests/pick-42").status_code == 200


@pytest.mark.parametrize("given", ["has spaces", "x" * 65, "semi;colon"])
def test_a_malformed_request_id_is_replaced_not_refused(client, given: str) -> None:
    r = client.get("/v1/model", headers={"X-Request-Id": given})
    assert r.status_code == 200
    assert re.fullmatch(r"[0-9a-f]{32}", r.headers["x-request-id"]), r.headers["x-request-id"]


def test_dashboard_files(make_client, tmp_path: Path) -> None:
    (tmp_path / "static").mkdir()
    (tmp_path / "index.html").write_text("<html>dash</html>")
    (tmp_path / "static" / "app.js").write_text("console.log(1)")
    (tmp_path / "secret.txt").write_text("no")
    c = make_client(dashboard_dir=tmp_path)
    r = c.get("/dashboard")
    assert (
        r.status_code == 200
        and "dash" in r.text
        and r.headers["content-type"].startswith("text/html")
    )
    assert c.get("/dashboard/static/app.js").text == "console.log(1)"
    assert c.get("/dashboard/static/../secret.txt").status_code == 404
    assert c.get("/dashboard/static/%2e%2e/secret.txt").status_code == 404
    assert c.get("/dashboard/static/nope.js").json()["error"]["code"] == "not_found"


def test_dashboard_absent(make_client, tmp_path: Path) -> None:
    c = make_client(dashboard_dir=tmp_path / "none")
    assert c.get("/dashboard").json()["error"]["code"] == "dashboard_not_found"
