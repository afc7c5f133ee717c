"""Per-camera consistency, pick risk and capture metrics: names and labels as in
docs/contracts.md section 4, and per-modality MC in the request window's summaries."""

from __future__ import annotations

import re
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
from api_helpers import files_of, metric

from service.api.metrics import MODALITY_MC_BUCKETS, CaptureMetrics, Metrics
from service.contract import Condition, Modality
from service.perception.consistency import MCScores, consistency_from_iou
from service.perception.sensor_health import Health


def label_sets(text: str, name: str) -> set[frozenset[str]]:
    """The label names of every sample of ``name``."""
    out = set()
    for line in text.splitlines():
        m = re.match(rf"^{re.escape(name)}(?:\{{(.*)\}})? ", line)
        if m:
            out.add(frozenset(re.findall(r'(\w+)="', m.group(1) or "")))
    return out


def fake_result(
    mode: Condition, risks: list[float | None], rgb_sharpness: float | None = None
) -> Any:
    """What ``Metrics.observe_segment`` reads of a SegmentResult."""
    mc = None
    if mode is Condition.FUSED:
        # Two fused objects: RGB matches both (IoU 0.9, 0.5), depth only the first (0.6).
        ious = {
            "rgb": np.array([[0.9, 0.0], [0.0, 0.5]]),
            "depth": np.array([[0.6, 0.0]]),
        }
        c = consistency_from_iou(ious)
        mc = MCScores(box=c, mask=c)
    health = {m: Health(m, "ok") for m in Modality}
    return SimpleNamespace(
        timings={"inference": 0.1},
        mode=mode,
        objects=[SimpleNamespace(reasons=[], mc=None, risk=r) for r in risks],
        health=health,
        mc=mc,
        rgb_sharpness=rgb_sharpness,
    )


def test_observe_segment_per_modality_and_risk() -> None:
    m = Metrics(0.5)
    m.observe_segment(fake_result(Condition.FUSED, [0.05, 0.7]))
    m.observe_segment(fake_result(Condition.RGB_ONLY, [None]))
    text = m.render()[0].decode()
    for kind in ("box", "mask"):
        for modality in ("rgb", "depth"):
            assert metric(text, "mmrnet_modality_mc_score_count", kind=kind, modality=modality) == 1
    # S_m: rgb (0.9 + 0.5) / 2 = 0.7, depth (0.6 + 0) / 2 = 0.3
    assert metric(text, "mmrnet_modality_mc_score_sum", kind="mask", modality="rgb") == 0.7
    assert metric(text, "mmrnet_modality_mc_score_sum", kind="mask", modality="depth") == 0.3
    assert label_sets(text, "mmrnet_modality_mc_score_count") == {frozenset({"kind", "modality"})}
    assert metric(text, "mmrnet_object_risk_count") == 2  # the rgb_only object has no risk
    assert metric(text, "mmrnet_object_risk_sum") == pytest.approx(0.75)
    assert label_sets(text, "mmrnet_object_risk_count") == {frozenset()}
    assert label_sets(text, "mmrnet_image_mc_score_count") == {frozenset({"kind"})}  # unchanged
    le = {float(x) for x in re.findall(r'mmrnet_modality_mc_score_bucket\{.*le="([0-9.]+)"', text)}
    assert le == set(MODALITY_MC_BUCKETS)


def test_rgb_sharpness_is_observed_for_frames_that_have_it() -> None:
    m = Metrics(0.5)
    m.observe_segment(fake_result(Condition.FUSED, [0.1], rgb_sharpness=0.97))
    m.observe_segment(fake_result(Condition.RGB_ONLY, [None], rgb_sharpness=0.41))
    m.observe_segment(fake_result(Condition.DEPTH_ONLY, [None]))  # no usable RGB: nothing
    text = m.render()[0].decode()
    assert metric(text, "mmrnet_rgb_sharpness_count") == 2
    assert metric(text, "mmrnet_rgb_sharpness_sum") == pytest.approx(1.38)
    assert metric(text, "mmrnet_rgb_sharpness_bucket", le="0.45") == 1
    assert label_sets(text, "mmrnet_rgb_sharpness_count") == {frozenset()}


def test_capture_counters() -> None:
    m = Metrics(0.5)
    c = CaptureMetrics(m)
    c.stored("low_mc")
    c.stored("sampled")
    c.dropped("queue_full")
    c.evicted(3)
    text = m.render()[0].decode()
    assert metric(text, "mmrnet_captured_total", reason="low_mc") == 1
    assert metric(text, "mmrnet_captured_total", reason="sampled") == 1
    assert metric(text, "mmrnet_capture_dropped_total", reason="queue_full") == 1
    assert metric(text, "mmrnet_capture_evicted_total") == 3


def test_service_exports_per_camera_consistency_and_risk(client, scene_files) -> None:
    before = client.get("/metrics").text
    body = client.post("/v1/segment", files=files_of(**scene_files)).json()
    client.post("/v1/segment", files=files_of(rgb=scene_files["rgb"]))  # rgb_only: none of it
    after = client.get("/metrics").text
    d = lambda name, **kw: metric(after, name, **kw) - metric(before, name, **kw)  # noqa: E731
    assert body["mode"] == "fused" and body["image_mc"] is not None, "no fused objects found"
    for kind in ("box", "mask"):
        for modality in ("rgb", "depth"):
            assert d("mmrnet_modality_mc_score_count", kind=kind, modality=modality) == 1
            s_m = body["image_mc"][f"{kind}_per_modality"][modality]
            assert d("mmrnet_modality_mc_score_sum", kind=kind, modality=modality) == pytest.approx(
                s_m
            )
    with_risk = [o["risk"] for o in body["objects"] if o["risk"] is not None]
    assert d("mmrnet_object_risk_count") == len(with_risk)
    assert d("mmrnet_object_risk_sum") == pytest.approx(sum(with_risk), abs=1e-3)


def test_request_summaries_carry_per_modality_mc(client, scene_files) -> None:
    body = client.post("/v1/segment", files=files_of(**scene_files)).json()
    summary = next(
        r for r in client.get("/v1/requests").json()["requests"] if r["id"] == body["request_id"]
    )
    assert summary["image_mc"] == body["image_mc"]
    assert set(summary["image_mc"]["mask_per_modality"]) == {"rgb", "depth"}
    detail = client.get(f"/v1/requests/{body['request_id']}").json()
    assert detail["image_mc"] == summary["image_mc"]
