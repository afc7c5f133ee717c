"""Silent faults in the pick risk's fit and in the fault sweep, through the bundled model."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("sklearn")

from model_export.data.dataset import BinPickingDataset
from model_export.evaluation.metrics import GOOD_IOU
from model_export.risk.collect import best_ious, collect
from model_export.risk.report import render_sweep
from model_export.risk.silent_faults import (
    HELD_OUT_OF_RISK_FIT,
    RISK_FIT_FAULTS,
    SILENT_FAULTS,
    FaultMix,
    scene_bytes,
)
from model_export.risk.sweep import HARMLESS_AP, SEPARATES, sweep, verdict
from service.dataplane.result import SegmentParams
from service.dataplane.segment import run_segment
from service.inference.session import OnnxModel
from service.perception.risk import RiskModel
from service.settings import Settings

SAMPLE = Path(__file__).resolve().parent / "data" / "sample"
SAMPLE_ID = 2  # the one scene's id in its annotations.json


@pytest.fixture(scope="module")
def served(model_path: Path) -> tuple[OnnxModel, Settings]:
    settings = Settings(model_path=model_path, safety_policy="mc", intra_op_threads=2)
    return OnnxModel(model_path, 2, 1), settings


def test_fault_mix_draws_a_share_of_scenes_deterministically() -> None:
    mix = FaultMix(0.3, seed=1)
    draws = [mix.draw(i) for i in range(2000)]
    faulted = [d for d in draws if d is not None]
    assert 0.26 < len(faulted) / len(draws) < 0.34
    assert {fault.name for fault, _, _ in faulted} == set(RISK_FIT_FAULTS)
    assert not set(HELD_OUT_OF_RISK_FIT) & set(RISK_FIT_FAULTS)
    assert all(s in fault.severities for fault, s, _ in faulted)
    # The same scene id gets the same fault and severity on every run.
    again = FaultMix(0.3, seed=1)
    for i in (0, 7, 1999):
        a, b = draws[i], again.draw(i)
        assert (a is None) == (b is None)
        if a is not None and b is not None:
            assert (a[0].name, a[1]) == (b[0].name, b[1])
    assert FaultMix(0.0).draw(5) is None


@pytest.mark.parametrize(
    "share, families",
    [(1.5, RISK_FIT_FAULTS), (-0.1, RISK_FIT_FAULTS), (0.3, ("nope",)), (0.3, ())],
)
def test_fault_mix_rejects_what_it_cannot_draw(share: float, families: tuple[str, ...]) -> None:
    with pytest.raises(ValueError):
        FaultMix(share, families=families)


def test_collect_sends_faulted_scenes_through_the_service(served) -> None:
    model, settings = served
    clean = collect(model, SAMPLE, settings, progress=False)
    assert len(clean.bad) >= 5, "the bundled model should find the sample's objects"
    assert not clean.faulted.any()
    # share 0 sends the stored files (onnxruntime's threaded sums vary by ~1e-10 run to run).
    np.testing.assert_allclose(
        collect(model, SAMPLE, settings, progress=False, faults=FaultMix(0.0)).features,
        clean.features,
        rtol=1e-7,
        atol=1e-8,
    )

    worst = next(
        mix
        for seed in range(100)
        if (mix := FaultMix(1.0, seed=seed, families=("depth_shift",))).draw(SAMPLE_ID)[1] == 12
    )
    shifted = collect(model, SAMPLE, settings, progress=False, faults=worst)
    assert shifted.faulted.all()
    # Depth 12 px off RGB: the depth pass stops agreeing with the fused output (S_depth falls),
    # while the RGB pass, untouched, does not fall as far.
    depth_drop = clean.column("image_mc_mask_depth")[0] - shifted.column("image_mc_mask_depth")[0]
    rgb_drop = clean.column("image_mc_mask_rgb")[0] - shifted.column("image_mc_mask_rgb")[0]
    assert depth_drop > 0.02 and depth_drop > rgb_drop


def test_fault_sweep_measures_both_policies_and_marks_held_out_faults(served, tmp_path) -> None:
    model, settings = served
    risk = RiskModel.load(settings.resolved_risk_path)
    result = sweep(model, risk, SAMPLE, settings, limit=1, seed=0)
    result |= {"command": "test", "safety_policy": settings.safety_policy}
    assert set(result["faults"]) == set(SILENT_FAULTS)
    for name, fault in result["faults"].items():
        assert fault["in_risk_fit"] == (name not in HELD_OUT_OF_RISK_FIT)
        for r in fault["severities"].values():
            for policy in ("risk", "mc"):
                assert 0.0 <= r[f"bad_passed_{policy}"] <= 1.0
                assert 0.0 <= r[f"good_blocked_{policy}"] <= 1.0
    # The sweep's MC-policy verdicts on the clean frame are the ones the service serves.
    clean = result["clean"]
    assert clean["mask_ap"] > 20, "the bundled model should segment the sample scene"
    served_result = run_segment(
        model,
        settings,
        SegmentParams.defaults(settings, model.info.score_threshold),
        (SAMPLE / "rgb.png").read_bytes(),
        (SAMPLE / "depth.png").read_bytes(),
        "test",
    )
    truth = json.loads((SAMPLE / "annotations.json").read_text())["annotations"]
    good = best_ious(served_result, truth) >= GOOD_IOU
    blocked = [not o.pick_safe for o, g in zip(served_result.objects, good, strict=True) if g]
    assert clean["good_blocked_mc"] == pytest.approx(np.mean(blocked))
    render_sweep(json.loads(json.dumps(result)), tmp_path / "sweep")
    table = (tmp_path / "sweep.md").read_text()
    for name in HELD_OUT_OF_RISK_FIT:
        assert f"| {name}* |" in table
    assert "| depth_shift |" in table and "n/a" not in table.split("| fault |")[1]
    # Every family gets a verdict sentence, with its note where it has one.
    verdicts = table.split("## What MC separates")[1]
    for name, fault in SILENT_FAULTS.items():
        assert f"- **{name}**: " in verdicts and fault.note in verdicts


def _family(image_mc: float, s_m: float, confidence: float, ap: float) -> dict:
    weak = {"auroc_image_mc": 0.5, "auroc_modality_mc": 0.5, "auroc_confidence": 0.5}
    strongest = {
        "auroc_image_mc": image_mc,
        "auroc_modality_mc": s_m,
        "auroc_confidence": confidence,
        "mask_ap": ap,
    }
    return {"severities": {"mild": {**weak, "mask_ap": 44.0}, "strong": strongest}}


def test_verdict_judges_the_strongest_severity_by_the_better_mc_signal() -> None:
    clean_ap = 44.0
    separated = verdict(_family(0.60, 0.80, 0.60, 30.0), clean_ap)
    assert separated["kind"] == "separated" and separated["signal"] == "S_m"
    assert separated["severity"] == "strong"
    assert separated["margin_over_confidence"] == pytest.approx(0.20)
    # Just under the bar, the AP it costs decides between harmless and missed.
    under = 0.60 + SEPARATES - 0.01
    assert verdict(_family(under, 0.5, 0.60, clean_ap - 1.0), clean_ap)["kind"] == "harmless"
    missed = verdict(_family(under, 0.5, 0.60, clean_ap - HARMLESS_AP - 1.0), clean_ap)
    assert missed["kind"] == "missed" and missed["signal"] == "image MC"
    assert missed["mask_ap_cost"] == pytest.approx(HARMLESS_AP + 1.0)


def test_the_frame_guard_stops_a_frame_with_flying_depth_pixels(served) -> None:
    """Through the served pipeline, default (risk) policy: a clean frame keeps its pick-safe
    objects; with every depth edge pixel flying, S_depth collapses and the guard stops them all."""
    model, _ = served
    settings = Settings(model_path=model.info.path, intra_op_threads=2)
    assert settings.safety_policy == "risk"
    risk = RiskModel.load(settings.resolved_risk_path)
    assert risk.image_mc_threshold is not None
    raw = BinPickingDataset(SAMPLE).load_raw(0)
    params = SegmentParams.defaults(settings, model.info.score_threshold)
    flying = SILENT_FAULTS["depth_flying_pixels"].apply(raw, np.random.default_rng(0), 1.0)
    results = {
        name: run_segment(model, settings, params, *scene_bytes(scene), name, risk)
        for name, scene in (("clean", raw), ("flying", flying))
    }
    clean, faulted = results["clean"], results["flying"]
    assert clean.mc is not None and faulted.mc is not None
    assert clean.mc.mask.image_mc >= risk.image_mc_threshold
    assert any(o.pick_safe for o in clean.objects)
    assert not any("image_mc_below_threshold" in o.reasons for o in clean.objects)
    assert faulted.mc.mask.image_mc < risk.image_mc_threshold and faulted.objects
    assert all(o.reasons[0] == "image_mc_below_threshold" for o in faulted.objects)
    assert faulted.policy.image_mc_threshold == risk.image_mc_threshold
