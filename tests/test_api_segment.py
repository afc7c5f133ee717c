"""POST /v1/segment and /v1/segment/overlay through the real app and the bundled model."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from api_helpers import files_of, npy_bytes, png_bytes
from pycocotools import mask as mask_utils

from service.dataplane.timing import StageTimer
from service.perception.consistency import box_consistency, mask_consistency
from service.perception.masks import decode_rle

SAMPLE = Path(__file__).resolve().parent / "data" / "sample"
# Objects of the sample scene the model must find (mask IoU >= 0.5 with an annotation, one to
# one). Measured with the bundled model 0.2.0: fused 13, rgb_only 9, depth_only 13 of the 20
# annotated objects. The floors sit a few below so that a retrained model that is reasonable
# passes, while a preprocessing or decoding regression that loses the detections fails.
MATCH_FLOOR = {"fused": 8, "rgb_only": 5, "depth_only": 5}


def post(client, data: dict | None = None, **parts: bytes | None):
    return client.post("/v1/segment", files=files_of(**parts), data=data or {})


def matched_objects(objects: list[dict], annotations: list[dict], min_iou: float = 0.5) -> int:
    """Predicted masks matched one to one to annotated masks at IoU >= ``min_iou`` (greedy by
    IoU, as COCO's matcher does)."""
    if not objects or not annotations:
        return 0
    pred = [{"size": o["mask"]["size"], "counts": o["mask"]["counts"].encode()} for o in objects]
    true = [a["segmentation"] for a in annotations]
    true = [{"size": t["size"], "counts": t["counts"].encode()} for t in true]
    iou = np.asarray(mask_utils.iou(pred, true, [0] * len(true)))
    used_p: set[int] = set()
    used_t: set[int] = set()
    for flat in np.argsort(-iou, axis=None):
        k, j = np.unravel_index(flat, iou.shape)
        if iou[k, j] < min_iou:
            break
        if k not in used_p and j not in used_t:
            used_p.add(int(k))
            used_t.add(int(j))
    return len(used_p)


@pytest.fixture(scope="module")
def sample_scene() -> tuple[dict[str, bytes], list[dict]]:
    """The repository's sample scene as uploaded bytes, with its annotations."""
    if not (SAMPLE / "annotations.json").is_file():
        pytest.skip("tests/data/sample/annotations.json missing")
    files = {"rgb": (SAMPLE / "rgb.png").read_bytes(), "depth": (SAMPLE / "depth.png").read_bytes()}
    annotations = json.loads((SAMPLE / "annotations.json").read_text())["annotations"]
    return files, annotations


@pytest.mark.parametrize(
    ("parts", "mode"),
    [(("rgb", "depth"), "fused"), (("rgb",), "rgb_only"), (("depth",), "depth_only")],
)
def test_model_finds_the_sample_scenes_objects(client, sample_scene, parts, mode) -> None:
    files, annotations = sample_scene
    body = post(client, **{p: files[p] for p in parts}).json()
    assert body["mode"] == mode
    found = matched_objects(body["objects"], annotations)
    assert found >= MATCH_FLOOR[mode], (
        f"{mode}: {found} of {len(annotations)} annotated objects found at mask IoU >= 0.5 "
        f"({body['n_objects']} detections); the floor is {MATCH_FLOOR[mode]}"
    )


def test_fused_response_shape(client, scene, scene_files) -> None:
    r = post(client, **scene_files)
    assert r.status_code == 200, r.text
    body = r.json()
    h, w = scene[0].shape[:2]
    assert body["mode"] == "fused"
    assert body["image"] == {"width": w, "height": h}
    assert body["health"]["rgb"]["status"] == body["health"]["depth"]["status"] == "ok"
    assert body["model"]["name"] and body["model"]["version"]
    assert set(body["thresholds"]) >= {
        "score",
        "risk",
        "image_mc",
        "mc_mask",
        "mc_box",
        "degraded_policy",
    }
    assert r.headers["x-request-id"] == body["request_id"]
    stages = {"decode", "health", "preprocess", "inference", "postprocess", "consistency", "encode"}
    assert stages | {"total"} <= set(body["timings_ms"])
    assert body["n_objects"] == len(body["objects"])
    assert body["n_unsafe"] == sum(not o["pick_safe"] for o in body["objects"])
    assert body["unimodal"] is None
    assert body["objects"], "no detections: every per-object check below would pass vacuously"
    for o in body["objects"]:
        x0, y0, x1, y1 = o["box"]
        assert 0 <= x0 <= x1 <= w and 0 <= y0 <= y1 <= h
        assert o["score"] >= body["thresholds"]["score"]
        assert o["mc"] is not None and 0 <= o["mc"]["mask"] <= 1
        assert set(o["mc"]["box_per_modality"]) == {"rgb", "depth"}
        assert o["pick_safe"] == (not o["reasons"])


def test_rle_round_trip_at_upload_resolution(client, scene_files, scene) -> None:
    body = post(client, **scene_files).json()
    h, w = scene[0].shape[:2]
    assert body["objects"]
    for o in body["objects"]:
        assert o["mask"]["size"] == [h, w]
        mask = decode_rle([o["mask"]])[0]
        assert mask.shape == (h, w)
        assert int(mask.sum()) == o["area"]


def test_mc_matches_independent_computation(client, scene_files) -> None:
    body = post(client, {"include_unimodal": "true"}, **scene_files).json()
    objs, uni = body["objects"], body["unimodal"]
    assert set(uni) == {"rgb", "depth"}
    assert objs and uni["rgb"] and uni["depth"], "MC checked against nothing"
    fused_boxes = np.array([o["box"] for o in objs], np.float64).reshape(-1, 4)
    boxes = {m: np.array([d["box"] for d in uni[m]], np.float64).reshape(-1, 4) for m in uni}
    masks = {m: [d["mask"] for d in uni[m]] for m in uni}
    box_mc = box_consistency(fused_boxes, boxes)
    mask_mc = mask_consistency([o["mask"] for o in objs], masks)
    for k, o in enumerate(objs):
        # boxes in the response are rounded to 0.01 px
        assert o["mc"]["box"] == pytest.approx(box_mc.object_mc[k], abs=2e-3)
        assert o["mc"]["mask"] == pytest.approx(mask_mc.object_mc[k], abs=1e-9)
        for m in ("rgb", "depth"):
            assert o["mc"]["mask_per_modality"][m] == pytest.approx(
                mask_mc.per_modality[m][k], abs=1e-9
            )
    assert body["image_mc"]["mask"] == pytest.approx(mask_mc.image_mc, abs=1e-9)
    assert body["image_mc"]["mask_per_modality"]["depth"] == pytest.approx(
        mask_mc.modality_mc["depth"], abs=1e-9
    )


@pytest.mark.parametrize(
    ("parts", "mode", "missing"),
    [(("rgb",), "rgb_only", "depth"), (("depth",), "depth_only", "rgb")],
)
def test_single_modality_is_degraded(client, scene_files, parts, mode, missing) -> None:
    body = post(client, **{p: scene_files[p] for p in parts}).json()
    assert body["mode"] == mode
    assert body["image_mc"] is None
    assert body["health"][missing] == {
        "status": "missing",
        "reason": "missing",
        "detail": f"no {missing} image was uploaded",
    }
    for o in body["objects"]:
        assert o["mc"] is None
        assert not o["pick_safe"] and o["reasons"] == ["degraded_mode"]
    # The one uploaded modality's input chain is timed stage by stage.
    assert {"decode", "health", "preprocess"} <= set(body["timings_ms"])
    assert body["timings_ms"]["decode"] > 0 and body["timings_ms"]["preprocess"] > 0


def test_degraded_score_policy(make_client, scene_files) -> None:
    c = make_client(degraded_policy="score", degraded_score_threshold=0.0)
    body = post(c, **{"rgb": scene_files["rgb"]}).json()
    assert body["thresholds"]["degraded_policy"] == "score"
    assert all(o["pick_safe"] for o in body["objects"])


@pytest.mark.parametrize(
    ("fault", "reason"),
    [
        (lambda rgb: np.zeros_like(rgb), "rgb_black"),
        (lambda rgb: np.full_like(rgb, 255), "rgb_saturated"),
        (lambda rgb: np.full_like(rgb, 90), "rgb_constant"),
    ],
)
def test_rgb_fault_falls_back_to_depth(client, scene, scene_files, fault, reason) -> None:
    r = post(client, rgb=png_bytes(fault(scene[0])), depth=scene_files["depth"])
    body = r.json()
    assert body["mode"] == "depth_only"
    assert body["health"]["rgb"]["status"] == "failed"
    assert body["health"]["rgb"]["reason"] == reason


@pytest.mark.parametrize(
    ("fault", "reason"),
    [
        (lambda d: np.zeros_like(d), "depth_empty"),
        (
            lambda d: np.where(np.arange(d.size).reshape(d.shape) % 20 == 0, d, 0),
            "depth_mostly_invalid",
        ),
        (lambda d: np.full_like(d, 800), "depth_constant"),
    ],
)
def test_depth_fault_falls_back_to_rgb(client, scene, scene_files, fault, reason) -> None:
    depth = fault(scene[1]).astype(np.uint16)
    body = post(client, rgb=scene_files["rgb"], depth=png_bytes(depth)).json()
    assert body["mode"] == "rgb_only"
    assert body["health"]["depth"]["reason"] == reason
    assert all(o["reasons"] == ["degraded_mode"] for o in body["objects"])


def test_both_faulty_is_422(client, scene) -> None:
    r = post(
        client, rgb=png_bytes(np.zeros_like(scene[0])), depth=png_bytes(np.zeros_like(scene[1]))
    )
    assert r.status_code == 422
    err = r.json()["error"]
    assert err["code"] == "no_usable_modality"
    assert "rgb_black" in err["message"] and "depth_empty" in err["message"]


def test_depth_formats_agree(client, scene, scene_files) -> None:
    """16-bit PNG (mm), .npy float32 (m) and float TIFF (m) give the same result."""
    metres = scene[1].astype(np.float32) / 1000.0
    ok, tiff = cv2.imencode(".tiff", metres)
    assert ok
    results = [
        post(client, rgb=scene_files["rgb"], depth=d).json()
        for d in (scene_files["depth"], npy_bytes(metres), tiff.tobytes())
    ]
    assert all(r["mode"] == "fused" for r in results)
    boxes = [[o["box"] for o in r["objects"]] for r in results]
    assert boxes[0], "equal because all three are empty would prove nothing"
    assert boxes[0] == boxes[1] == boxes[2]


def test_depth_scale_field(client, scene, scene_files) -> None:
    centimetres = (scene[1] // 10).astype(np.uint16)
    a = post(client, rgb=scene_files["rgb"], depth=scene_files["depth"]).json()
    b = post(
        client, {"depth_scale": "0.01"}, rgb=scene_files["rgb"], depth=png_bytes(centimetres)
    ).json()
    assert b["thresholds"]["depth_scale"] == 0.01
    assert b["mode"] == "fused"
    assert a["objects"] and b["objects"]
    assert len(a["objects"]) == pytest.approx(len(b["objects"]), abs=2)


def test_threshold_fields(make_client, scene_files) -> None:
    # The MC thresholds decide pick safety under the "mc" safety policy (the default "risk"
    # policy judges by the calibrated risk instead).
    client = make_client(safety_policy="mc")
    body = post(
        client,
        {"score_threshold": "0.9", "mc_mask_threshold": "1.0", "mc_box_threshold": "0"},
        **scene_files,
    ).json()
    assert body["thresholds"]["score"] == 0.9
    assert body["thresholds"]["mc_mask"] == 1.0
    assert body["objects"]
    for o in body["objects"]:
        assert o["score"] >= 0.9
        if o["mc"]["mask"] < 1.0:
            assert "mc_mask_below_threshold" in o["reasons"]
        assert "mc_box_below_threshold" not in o["reasons"]


def test_the_deprecated_mc_threshold_still_sets_the_mask_mc_threshold(client, scene_files) -> None:
    body = post(client, {"mc_threshold": "0.6"}, **scene_files).json()
    assert body["thresholds"]["mc_mask"] == 0.6
    r = post(client, {"mc_threshold": "0.6", "mc_mask_threshold": "0.6"}, **scene_files)
    assert r.status_code == 422 and r.json()["error"]["code"] == "duplicate_field"
    assert "deprecated name of mc_mask_threshold" in r.json()["error"]["message"]


def test_the_openapi_form_lists_every_field_of_the_form(client) -> None:
    from service.api.forms import DEPRECATED_FIELDS, FILE_FIELDS, VALUE_FIELDS

    op = client.get("/openapi.json").json()["paths"]["/v1/segment"]["post"]
    props = op["requestBody"]["content"]["multipart/form-data"]["schema"]["properties"]
    assert set(props) == {*FILE_FIELDS, *VALUE_FIELDS, *DEPRECATED_FIELDS}
    assert all(props[old]["deprecated"] for old in DEPRECATED_FIELDS)


def test_depth_same_aspect_ratio_is_resized(client, scene, scene_files) -> None:
    h, w = scene[1].shape
    half = cv2.resize(scene[1], (w // 2, h // 2), interpolation=cv2.INTER_NEAREST)
    body = post(client, rgb=scene_files["rgb"], depth=png_bytes(half)).json()
    assert body["mode"] == "fused"
    assert body["image"] == {"width": w, "height": h}


def test_upload_size_differs_from_model_size(client, scene) -> None:
    """Boxes and masks come back in the pixels of the upload, whatever the model size."""
    big = [cv2.resize(a, None, fx=1.5, fy=1.5, interpolation=cv2.INTER_NEAREST) for a in scene]
    body = post(client, rgb=png_bytes(big[0]), depth=png_bytes(big[1])).json()
    h, w = big[0].shape[:2]
    assert body["image"] == {"width": w, "height": h}
    for o in body["objects"]:
        assert o["mask"]["size"] == [h, w]


def test_jpeg_rgb(client, scene, scene_files) -> None:
    ok, jpg = cv2.imencode(".jpg", cv2.cvtColor(scene[0], cv2.COLOR_RGB2BGR))
    assert ok
    r = client.post(
        "/v1/segment",
        files={
            "rgb": ("rgb.jpg", jpg.tobytes(), "image/jpeg"),
            "depth": ("d.png", scene_files["depth"], "image/png"),
        },
    )
    assert r.status_code == 200 and r.json()["mode"] == "fused"


def test_overlay_png(client, scene, scene_files) -> None:
    r = client.post("/v1/segment/overlay", files=files_of(**scene_files))
    assert r.status_code == 200
    assert r.headers["content-type"] == "image/png"
    assert r.headers["x-mmrnet-mode"] == "fused"
    img = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == scene[0].shape


def test_stage_timer_adds_side_by_side_stages_at_their_slowest() -> None:
    main, rgb, depth = StageTimer(), StageTimer(), StageTimer()
    main.times = {"decode": 0.001}  # the RGB header, read before the chains start
    rgb.times = {"decode": 0.006, "health": 0.0002, "preprocess": 0.001}
    depth.times = {"decode": 0.004, "health": 0.0003, "preprocess": 0.003}
    main.add_slowest(rgb=rgb, depth=depth)
    assert main.times == pytest.approx({"decode": 0.007, "health": 0.0003, "preprocess": 0.003})
    assert list(main.times) == ["decode", "health", "preprocess"]


# --- 3D per object (docs/api.md, "3D per object") ------------------------------------------

# The sample scene's camera, from tests/data/sample/annotations.json.
SAMPLE_INTRINSICS = {"fx": 286.02055158979795, "fy": 286.02055158979795, "cx": 159.5, "cy": 119.5}


def test_3d_per_object_and_pick_order(client, sample_scene) -> None:
    files, annotations = sample_scene
    body = post(client, {"intrinsics": json.dumps(SAMPLE_INTRINSICS)}, **files).json()
    assert body["geometry_unavailable"] is None
    assert (
        body["camera"]["intrinsics_source"] == "request"
        and body["camera"]["camera_to_robot"] is None
    )
    assert "geometry" in body["timings_ms"]
    objects = {o["id"]: o for o in body["objects"]}
    with_pick = [o for o in objects.values() if o["geometry"]["pick"] is not None]
    assert len(with_pick) >= 0.6 * len(objects)  # a floor: 13 of 13 with the bundled model
    for o in objects.values():
        g = o["geometry"]
        assert o["verdict"] == ("safe" if o["pick_safe"] else "unsafe")  # fused mode
        assert 0 <= g["valid_depth_fraction"] <= 1 and g["robot"] is None
        if g["centroid_m"] is not None:
            assert 0.3 < g["centroid_m"][2] < 1.5  # the sample's bin is ~0.65 m away
        p = g["pick"]
        if p is None:
            assert g["pick_unavailable"] in {
                "too_little_valid_depth",
                "no_room_for_gripper",
                "no_flat_patch",
            }
            continue
        u, v = p["pixel"]
        mask = decode_rle([o["mask"]])[0]
        assert mask[round(v), round(u)], "the pick point lies on the object"
        n = np.asarray(p["normal"])
        assert abs(np.linalg.norm(n) - 1) < 1e-3 and n @ np.asarray(p["point_m"]) < 0
        np.testing.assert_allclose(p["approach"], -n, atol=1e-4)
        assert p["clearance_m"] >= 0.009 and p["flatness_mm"] <= 3.0
    # pick_order: the pick-safe objects with a pick point, least risky band first, then top-most
    eligible = {i for i, o in objects.items() if o["pick_safe"] and o["geometry"]["pick"]}
    order = body["pick_order"]
    assert set(order) == eligible and len(order) >= 1
    keys = [
        (int(objects[i]["risk"] // 0.05), objects[i]["geometry"]["pick"]["point_m"][2])
        for i in order
    ]
    assert keys == sorted(keys)
    # Centroids near the ground truth of the objects they match (the full check: geometry-eval).
    truth_ok = matched_objects(list(objects.values()), annotations) >= MATCH_FLOOR["fused"]
    assert truth_ok


def test_3d_in_the_robot_frame_and_from_the_settings(make_client, sample_scene) -> None:
    files, _ = sample_scene
    to_robot = [[0, -1, 0, 0.4], [-1, 0, 0, 0.1], [0, 0, -1, 0.9], [0, 0, 0, 1]]  # looking down
    intrinsics = {**SAMPLE_INTRINSICS, "fx": 572.04, "fy": 572.04, "cx": 319.5, "cy": 239.5}
    c = make_client(intrinsics={**intrinsics, "width": 640, "height": 480})  # scaled to 320x240
    body = post(c, {"camera_to_robot": json.dumps(to_robot)}, **files).json()
    assert body["camera"]["intrinsics_source"] == "settings"
    assert body["camera"]["intrinsics"] == pytest.approx(SAMPLE_INTRINSICS, abs=1e-3)
    assert body["camera"]["camera_to_robot_source"] == "request"
    t = np.asarray(to_robot, float)
    for o in body["objects"]:
        g = o["geometry"]
        if g["centroid_m"] is None:
            continue
        robot = g["robot"]
        expected = t[:3, :3] @ np.asarray(g["centroid_m"]) + t[:3, 3]
        np.testing.assert_allclose(robot["centroid_m"], expected, atol=2e-4)
        if g["pick"] is not None:
            np.testing.assert_allclose(robot["normal"], t[:3, :3] @ g["pick"]["normal"], atol=2e-4)
            assert robot["approach"][2] < 0  # the camera looks down: the tool moves down (z up)


def test_no_3d_without_intrinsics_or_depth(client, scene_files) -> None:
    body = post(client, **scene_files).json()  # no intrinsics, none configured
    assert body["geometry_unavailable"] == "no_intrinsics" and body["camera"] is None
    assert body["pick_order"] == [] and all(o["geometry"] is None for o in body["objects"])
    data = {"intrinsics": json.dumps(SAMPLE_INTRINSICS)}
    body = post(client, data, rgb=scene_files["rgb"]).json()
    assert body["mode"] == "rgb_only" and body["geometry_unavailable"] == "no_depth"
    assert all(o["verdict"] == "degraded" and o["geometry"] is None for o in body["objects"])


def test_overlay_views_and_request_detail(client, scene_files) -> None:
    data = {"intrinsics": json.dumps(SAMPLE_INTRINSICS)}
    posted = client.post("/v1/segment/overlay", files=files_of(**scene_files), data=data)
    rid = posted.headers["x-mmrnet-request-id"]
    verdict = client.get(f"/v1/requests/{rid}/overlay.png")
    passes = client.get(f"/v1/requests/{rid}/overlay.png?view=passes")
    assert verdict.content == posted.content  # the default view, served from the cache
    assert passes.status_code == 200 and passes.content != verdict.content
    assert client.get(f"/v1/requests/{rid}/overlay.png?view=passes").content == passes.content
    assert client.get(f"/v1/requests/{rid}/overlay.png?view=nope").status_code == 422
    detail = client.get(f"/v1/requests/{rid}").json()
    assert detail["camera"]["intrinsics_source"] == "request"
    assert detail["pick_order"] and detail["geometry_unavailable"] is None
    assert all(o["verdict"] in ("safe", "unsafe") for o in detail["objects"])
    assert any(o["geometry"]["pick"] for o in detail["objects"])
