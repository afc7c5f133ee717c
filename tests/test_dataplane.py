"""The dataplane without HTTP: a small fake model behind the ``SegmentationModel`` protocol."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from api_helpers import png_bytes

from service.contract import CONDITIONS, Condition, Modality
from service.dataplane.conditions import DEPTH_UNUSABLE, decide_condition
from service.dataplane.errors import InputError, NoUsableModalityError, UnusableInputError
from service.dataplane.geometry import geometry_params, mask_crops
from service.dataplane.model import SegmentationModel
from service.dataplane.postprocess import Detections, ObjectMC, consistency, detections_at
from service.dataplane.result import SegmentParams, SegmentResult
from service.dataplane.safety import PickPolicy, decide_safety, primary_reason
from service.dataplane.segment import run_segment
from service.inference.session import ModelInfo, ModelOutput, OnnxModel, PassOutput
from service.perception.letterbox import Letterbox, resize
from service.perception.masks import decode_rle
from service.perception.preprocess import DepthRange
from service.perception.sensor_health import Health
from service.settings import Settings

REPO = Path(__file__).resolve().parent.parent
H_IN, W_IN, M = 24, 32, 28  # the fake model's input size and mask size
H_UP, W_UP = 48, 64  # uploads: twice the model size
MODEL_SIZE = Letterbox.fit(W_IN, H_IN, W_IN, H_IN)  # detections at the model size itself
# Model-input pixels: two objects; the depth-only pass sees only the first one.
BOX_A, BOX_B = [2, 2, 12, 10], [16, 4, 28, 20]
SCORES = [0.9, 0.6]
OK = Health(Modality.RGB, "ok"), Health(Modality.DEPTH, "ok")
RGB_BLACK = Health(Modality.RGB, "failed", "rgb_black", "100.0% of pixels are black")
DEPTH_EMPTY = Health(Modality.DEPTH, "failed", "depth_empty", "no valid depth pixel")


def pass_of(boxes: list[list[int]], scores: list[float]) -> PassOutput:
    return PassOutput(
        boxes=np.array(boxes, np.float32).reshape(-1, 4),
        scores=np.array(scores, np.float32),
        masks=np.ones((len(scores), M, M), np.float32),
    )


@dataclass
class FakeModel:
    """Deterministic passes keyed by Condition; records the presence of every call."""

    info: ModelInfo = field(
        default_factory=lambda: ModelInfo("fake", "fake", "0", "fake", H_IN, W_IN, M, 0.5)
    )
    calls: list[tuple[float, float]] = field(default_factory=list)

    def run(
        self, rgb: np.ndarray | None, depth: np.ndarray | None, presence: tuple[float, float]
    ) -> ModelOutput:
        assert (rgb is not None, depth is not None) == (bool(presence[0]), bool(presence[1]))
        self.calls.append(presence)
        return ModelOutput(
            {
                Condition.FUSED: pass_of([BOX_A, BOX_B], SCORES),
                Condition.RGB_ONLY: pass_of([BOX_A, BOX_B], SCORES),
                Condition.DEPTH_ONLY: pass_of([BOX_A], SCORES[:1]),
            },
            None,
        )


def rgb_upload(fault: str | None = None) -> bytes:
    rgb = np.random.default_rng(0).integers(30, 220, (H_UP, W_UP, 3), dtype=np.uint8)
    return png_bytes(np.zeros_like(rgb) if fault == "black" else rgb)


def depth_upload(valid: np.ndarray | None = None) -> bytes:
    mm = (800 + np.arange(H_UP * W_UP).reshape(H_UP, W_UP) % 97).astype(np.uint16)
    if valid is not None:
        mm[~valid] = 0
    return png_bytes(mm)


def params(**kw: float | bool | None) -> SegmentParams:
    base: dict = {
        "score_threshold": 0.5,
        "mc_mask_threshold": 0.72,
        "mc_box_threshold": 0.5,
        "depth_scale": None,
        "include_unimodal": False,
    }
    return SegmentParams(**{**base, **kw})


def segment(
    model: SegmentationModel,
    rgb: bytes | None,
    depth: bytes | None,
    settings: Settings | None = None,
    **kw: float | bool | None,
) -> SegmentResult:
    # Fake models have no risk model: the MC policy (the risk policy has tests of its own).
    settings = settings or Settings(degraded_policy="unsafe", safety_policy="mc")
    return run_segment(model, settings, params(**kw), rgb, depth, "req")


# --- the condition from sensor health ---------------------------------------------------------


@pytest.mark.parametrize(
    ("rgb", "depth", "condition"),
    [
        (OK[0], OK[1], Condition.FUSED),
        (OK[0], DEPTH_EMPTY, Condition.RGB_ONLY),
        (OK[0], Health.missing(Modality.DEPTH), Condition.RGB_ONLY),
        (RGB_BLACK, OK[1], Condition.DEPTH_ONLY),
        (Health.missing(Modality.RGB), OK[1], Condition.DEPTH_ONLY),
    ],
)
def test_condition_from_health(rgb: Health, depth: Health, condition: Condition) -> None:
    assert decide_condition({Modality.RGB: rgb, Modality.DEPTH: depth}) is condition


def test_depth_refused_by_preprocessing_does_not_count() -> None:
    health = {Modality.RGB: OK[0], Modality.DEPTH: OK[1]}
    assert decide_condition(health, depth_usable=False) is Condition.RGB_ONLY
    assert decide_condition({Modality.DEPTH: OK[1]}) is Condition.DEPTH_ONLY  # rgb: missing
    with pytest.raises(NoUsableModalityError) as err:
        decide_condition({Modality.RGB: RGB_BLACK, Modality.DEPTH: OK[1]}, depth_usable=False)
    assert err.value.health[Modality.DEPTH].reason == DEPTH_UNUSABLE


def test_no_usable_modality_names_both_reasons() -> None:
    with pytest.raises(NoUsableModalityError) as err:
        decide_condition({Modality.RGB: RGB_BLACK, Modality.DEPTH: DEPTH_EMPTY})
    e = err.value
    assert isinstance(e, UnusableInputError) and e.code == "no_usable_modality"
    assert e.message == (
        "no usable modality: rgb: rgb_black (100.0% of pixels are black); "
        "depth: depth_empty (no valid depth pixel)"
    )
    assert {m: h.reason for m, h in e.health.items()} == {
        Modality.RGB: "rgb_black",
        Modality.DEPTH: "depth_empty",
    }


# --- postprocessing: threshold, paste + RLE at the target size, MC -----------------------------


def test_detections_at_keeps_scores_at_or_above_the_threshold() -> None:
    p = pass_of([BOX_A, BOX_B, BOX_A], [0.9, 0.5, 0.49])
    d = detections_at(p, 0.5, MODEL_SIZE)
    assert len(d) == 2 and d.scores.tolist() == pytest.approx([0.9, 0.5])
    assert len(detections_at(p, 0.95, MODEL_SIZE)) == 0


def test_detections_at_maps_boxes_and_masks_to_the_target_size() -> None:
    twice = Letterbox.fit(64, 48, W_IN, H_IN)
    d = detections_at(pass_of([BOX_A, [20, 15, 40, 30]], [0.9, 0.8]), 0.5, twice)
    np.testing.assert_allclose(d.boxes, [[4, 4, 24, 20], [40, 30, 64, 48]])  # clipped to 64x48
    masks = decode_rle(d.rles)
    assert masks.shape == (2, 48, 64) and all(r["size"] == [48, 64] for r in d.rles)
    np.testing.assert_array_equal(d.areas, masks.sum((1, 2)))
    assert not masks[0][:, :4].any() and not masks[0][20:].any()  # inside its box
    assert d.areas[0] >= 0.8 * 20 * 16  # a full mask fills most of the box


def test_a_detection_whose_mask_covers_no_pixel_is_dropped_and_the_3d_crops_follow() -> None:
    """An attack's 4096x1 upload returned an object of area 0: its mask, pasted at the upload
    size, covered no pixel. It is no object, and the 3D stage's crops skip it too."""
    p = pass_of([BOX_B, BOX_A, BOX_B], [0.9, 0.8, 0.7])
    p.masks[0] = 0.0  # the mask head sees nothing in the first box
    d = detections_at(p, 0.5, MODEL_SIZE)
    assert d.index.tolist() == [1, 2] and d.scores.tolist() == pytest.approx([0.8, 0.7])
    assert (d.areas > 0).all() and len(d.rles) == 2
    gp = geometry_params(Settings(), DepthRange(), W_IN, H_IN)
    crops = mask_crops(p, d.index, MODEL_SIZE, gp)
    assert [(x0, y0) for _, x0, y0, _, _ in crops] == [(2, 2), (16, 4)]  # BOX_A, then BOX_B


def test_consistency_by_modality() -> None:
    def at(boxes: list[list[int]]) -> Detections:
        return detections_at(pass_of(boxes, [0.9] * len(boxes)), 0.5, MODEL_SIZE)

    mc = consistency(
        at([BOX_A, BOX_B]), {Modality.RGB: at([BOX_A, BOX_B]), Modality.DEPTH: at([BOX_A])}
    )
    np.testing.assert_allclose(mc.box.object_mc, [1.0, 0.5])
    np.testing.assert_allclose(mc.mask.per_modality[Modality.DEPTH], [1.0, 0.0])
    assert mc.box.modality_mc == {Modality.RGB: 1.0, Modality.DEPTH: 0.5}


# --- pick safety -----------------------------------------------------------------------------


def test_pick_safety_reasons() -> None:
    unsafe = PickPolicy(0.72, 0.5, "unsafe", 0.95)
    by_score = PickPolicy(0.72, 0.5, "score", 0.8)
    assert decide_safety(Condition.RGB_ONLY, 0.99, None, unsafe) == ["degraded_mode"]
    assert decide_safety(Condition.DEPTH_ONLY, 0.9, None, by_score) == []
    assert decide_safety(Condition.DEPTH_ONLY, 0.7, None, by_score) == ["degraded_low_score"]
    assert primary_reason(["mc_box_below_threshold", "mc_mask_below_threshold"]) == (
        "mc_mask_below_threshold"
    )


def test_the_risk_policy_guards_a_frame_whose_image_mc_collapsed() -> None:
    mc = ObjectMC(box=0.9, mask=0.9, box_per_modality={}, mask_per_modality={})
    risk = PickPolicy(0.72, 0.5, "unsafe", 0.95, "risk", risk_threshold=0.2, image_mc_threshold=0.5)
    assert decide_safety(Condition.FUSED, 0.9, mc, risk, risk=0.1, image_mc=0.7) == []
    assert decide_safety(Condition.FUSED, 0.9, mc, risk, risk=0.1, image_mc=0.4) == [
        "image_mc_below_threshold"
    ]
    both = decide_safety(Condition.FUSED, 0.9, mc, risk, risk=0.3, image_mc=0.4)
    assert primary_reason(both) == "image_mc_below_threshold" and len(both) == 2
    # Without a guard (an older risk file) and under the MC policy, the frame's MC plays no part.
    unguarded = PickPolicy(0.72, 0.5, "unsafe", 0.95, "risk", risk_threshold=0.2)
    assert decide_safety(Condition.FUSED, 0.9, mc, unguarded, risk=0.1, image_mc=0.1) == []
    by_mc = PickPolicy(0.72, 0.5, "unsafe", 0.95, "mc", image_mc_threshold=0.5)
    assert decide_safety(Condition.FUSED, 0.9, mc, by_mc, image_mc=0.1) == []


# --- the whole request, through the fake model -------------------------------------------------


def test_fused_request_scores_mc_and_decides_safety() -> None:
    model = FakeModel()
    r = segment(model, rgb_upload(), depth_upload(), mc_box_threshold=0.6, include_unimodal=True)
    assert model.calls == [Condition.FUSED.presence]
    assert r.mode is Condition.FUSED and (r.width, r.height) == (W_UP, H_UP)
    assert set(r.unimodal) == {Modality.RGB, Modality.DEPTH}
    assert [len(r.unimodal[m]) for m in (Modality.RGB, Modality.DEPTH)] == [2, 1]
    a, b = r.objects
    assert a.box == [4.0, 4.0, 24.0, 20.0] and a.rle["size"] == [H_UP, W_UP]
    assert a.mc is not None and (a.mc.box, a.mc.mask) == (1.0, 1.0)
    assert a.pick_safe and a.reasons == []
    # B: the depth-only pass misses it, so half its consistency is gone.
    assert b.mc is not None and b.mc.box == 0.5 and b.mc.box_per_modality[Modality.DEPTH] == 0.0
    assert not b.pick_safe
    assert b.reasons == ["mc_mask_below_threshold", "mc_box_below_threshold"]
    assert r.n_unsafe == 1 and r.mc is not None and r.mc.box.image_mc == 0.75
    assert {"decode", "health", "preprocess", "inference", "postprocess", "consistency"} <= set(
        r.timings
    )


def test_score_threshold_drops_detections_everywhere() -> None:
    r = segment(FakeModel(), rgb_upload(), depth_upload(), score_threshold=0.7)
    assert [o.score for o in r.objects] == pytest.approx([0.9])
    assert r.objects[0].mc is not None and r.objects[0].mc.box == 1.0  # B took no part in MC


@pytest.mark.parametrize(
    ("parts", "condition"),
    [((True, False), Condition.RGB_ONLY), ((False, True), Condition.DEPTH_ONLY)],
)
def test_one_modality_runs_degraded_without_mc(
    parts: tuple[bool, bool], condition: Condition
) -> None:
    model = FakeModel()
    rgb, depth = (rgb_upload() if parts[0] else None), (depth_upload() if parts[1] else None)
    r = segment(model, rgb, depth)
    assert model.calls == [condition.presence]
    assert r.mode is condition and r.mc is None and r.unimodal == {}
    assert (r.width, r.height) == (W_UP, H_UP)
    assert len(r.objects) == 2
    assert all(o.mc is None and o.reasons == ["degraded_mode"] for o in r.objects)
    settings = Settings(degraded_policy="score", safety_policy="mc")
    r = segment(FakeModel(), rgb, depth, settings)  # 0.95 by default
    assert [o.reasons for o in r.objects] == [["degraded_low_score"]] * 2


def test_a_failed_modality_is_left_out() -> None:
    model = FakeModel()
    r = segment(model, rgb_upload("black"), depth_upload())
    assert r.mode is Condition.DEPTH_ONLY and model.calls == [Condition.DEPTH_ONLY.presence]
    assert r.health[Modality.RGB].reason == "rgb_black"


def test_depth_that_preprocessing_refuses_is_depth_unusable() -> None:
    # Valid where a row or column is odd: 75% valid at the upload size, so the health check
    # passes; the model-size map (nearest neighbour: even rows and columns) has none left.
    yy, xx = np.mgrid[:H_UP, :W_UP]
    valid = (yy % 2 == 1) | (xx % 2 == 1)
    assert not resize(valid.astype(np.uint8), W_IN, H_IN, nearest=True).any()
    model = FakeModel()
    r = segment(model, rgb_upload(), depth_upload(valid))
    assert r.mode is Condition.RGB_ONLY and model.calls == [Condition.RGB_ONLY.presence]
    h = r.health[Modality.DEPTH]
    assert (h.status, h.reason) == ("failed", DEPTH_UNUSABLE) and "invalid" in (h.detail or "")


def test_no_usable_modality_is_an_input_error() -> None:
    model = FakeModel()
    zeros = np.zeros((H_UP, W_UP), bool)
    with pytest.raises(NoUsableModalityError) as err:
        segment(model, rgb_upload("black"), depth_upload(zeros))
    assert err.value.code == "no_usable_modality" and model.calls == []
    assert {h.reason for h in err.value.health.values()} == {"rgb_black", "depth_empty"}
    with pytest.raises(InputError) as err:
        segment(model, None, None)
    assert err.value.code == "no_modality"


def test_bad_upload_is_an_input_error_with_its_code() -> None:
    with pytest.raises(InputError) as err:
        segment(FakeModel(), b"not an image", None)
    assert err.value.code == "rgb_unsupported_format"


# --- the real model behind the protocol ----------------------------------------------------------


def test_onnx_model_passes_are_found_by_condition(model_path: Path) -> None:
    model: SegmentationModel = OnnxModel(model_path, intra_op_threads=1)
    h, w = model.info.input_height, model.info.input_width
    rgb = np.zeros((3, h, w), np.float32)
    out = model.run(rgb, None, Condition.RGB_ONLY.presence)
    for c in CONDITIONS:
        assert c in out.passes and out.passes[c].masks.shape[1:] == (M, M)


def test_the_dataplane_imports_no_http_and_no_onnxruntime() -> None:
    code = (
        "import sys, service.dataplane.segment, service.dataplane.window\n"
        "bad = {'fastapi', 'starlette', 'onnxruntime'} & set(sys.modules)\n"
        "assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], cwd=REPO, check=True)
