"""INT8 quantization: `mmrnet quantize` writes a QDQ model that still finds the objects, a
card that records it and gates it against the float model, and the service serves it."""

from __future__ import annotations

import copy
import json
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import pytest
from api_helpers import files_of

from model_export.data.dataset import BinPickingDataset
from model_export.export.card import render_card
from model_export.model.config import ModelConfig, model_config
from model_export.quantization.gate import GATE_IMAGE_MC, GATE_MASK_AP, quality_gate
from service.cli import main
from service.contract import Condition
from service.inference.provenance import file_sha256
from service.inference.session import OnnxModel
from service.perception.consistency import box_iou

SAMPLE = Path(__file__).parent / "data" / "sample"


@pytest.fixture(scope="module")
def quantized(model_path: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("int8")
    for suffix in (".onnx", ".json"):
        shutil.copy(model_path.with_suffix(suffix), folder / f"float{suffix}")
    out = folder / "int8.onnx"
    argv = ["quantize", "--onnx", str(folder / "float.onnx"), "--out", str(out)]
    assert main([*argv, "--calibration", str(SAMPLE), "--calibration-scenes", "1"]) == 0
    return out


def test_convolutions_run_in_int8_and_the_contract_is_kept(
    quantized: Path, model_path: Path
) -> None:
    proto = onnx.load(str(quantized))
    ops = [n.op_type for n in proto.graph.node]
    assert ops.count("DequantizeLinear") > 50 and "QuantizeLinear" in ops
    assert "InstanceNormalization" in ops, "quantized from torch's GroupNorm form (default)"
    int8_weights = [t for t in proto.graph.initializer if t.data_type == onnx.TensorProto.INT8]
    assert len(int8_weights) >= 50, "per-channel int8 conv weights"
    meta = {p.key: p.value for p in proto.metadata_props}
    source = {p.key: p.value for p in onnx.load(str(model_path)).metadata_props}
    assert meta == {**source, "quantization": "int8-qdq"}
    assert quantized.stat().st_size < 0.5 * model_path.stat().st_size


def test_the_quantized_model_finds_what_the_float_model_finds(
    quantized: Path, model_path: Path
) -> None:
    sample = BinPickingDataset(SAMPLE, (240, 320))[0]
    runs = {
        name: OnnxModel(path, intra_op_threads=1).run(
            sample.rgb, sample.depth[0], Condition.FUSED.presence
        )
        for name, path in (("float", model_path), ("int8", quantized))
    }
    f, q = (runs[k].passes[Condition.FUSED] for k in ("float", "int8"))
    f_boxes, q_boxes = f.boxes[f.scores >= 0.5], q.boxes[q.scores >= 0.5]
    assert len(f_boxes) >= 5, "the float model finds the sample's objects"
    best = box_iou(f_boxes, q_boxes).max(axis=1)
    assert np.mean(best >= 0.8) >= 0.8, f"int8 boxes drift from float: {best.round(2)}"


def test_the_card_records_the_quantization(quantized: Path, model_path: Path) -> None:
    card = json.loads(quantized.with_suffix(".json").read_text())
    float_card = json.loads(model_path.with_suffix(".json").read_text())
    assert card["sha256"] == file_sha256(quantized) != float_card["sha256"]
    q = card["quantization"]
    assert q["source"]["sha256"] == float_card["sha256"]
    assert q["float_evaluation"] == float_card["evaluation"]
    assert card["training"] == float_card["training"] and card["evaluation"] == {}
    text = quantized.with_suffix(".md").read_text()
    assert "## Quantization (`mmrnet quantize`)" in text and "not measured" in text


def _evaluation(fused: float, rgb: float, depth: float, mc: float) -> dict[str, Any]:
    """The bundled card's evaluation with its test split's mask AP and image MC replaced."""
    card = json.loads((Path(__file__).parents[1] / "models/mmrnet_default.json").read_text())
    evaluation = copy.deepcopy(card["evaluation"])
    test = evaluation["splits"] = {"test": evaluation["splits"]["test"]}
    for condition, ap in (("fused", fused), ("rgb_only", rgb), ("depth_only", depth)):
        test["test"]["ap"][condition]["mask_ap"] = ap
    test["test"]["mc"]["image_mask"] = mc
    return evaluation


def test_the_gate_passes_within_its_limits_and_says_why_it_fails() -> None:
    float_eval = _evaluation(50.0, 40.0, 41.0, 0.720)
    ok = quality_gate(float_eval, _evaluation(49.2, 39.5, 41.3, 0.715))
    assert ok is not None and ok.passed
    ap_loss = quality_gate(float_eval, _evaluation(50.0, 40.0 - GATE_MASK_AP - 0.2, 41.0, 0.72))
    assert ap_loss is not None and not ap_loss.passed and "rgb_only" in ap_loss.reason
    mc_shift = quality_gate(float_eval, _evaluation(50.0, 40.0, 41.0, 0.72 + 2 * GATE_IMAGE_MC))
    assert mc_shift is not None and not mc_shift.passed and "image MC" in mc_shift.reason
    assert quality_gate(float_eval, {}) is None


def test_the_card_shows_float_and_int8_side_by_side(quantized: Path) -> None:
    card = json.loads(quantized.with_suffix(".json").read_text())
    card["quantization"]["float_evaluation"] = _evaluation(50.0, 40.0, 41.0, 0.72)
    card["evaluation"] = _evaluation(48.0, 39.8, 41.0, 0.72)
    text = render_card(card)
    assert "| test | fused | 50.0 | 48.0 | -2.0 |" in text
    assert "**failed**: fused mask AP -2.0" in text


def test_the_service_serves_the_quantized_model_by_setting(
    make_client: Callable[..., Any], quantized: Path, scene_files: dict[str, bytes]
) -> None:
    client = make_client(model_path=quantized, safety_policy="mc")  # no risk model fitted here
    model = client.get("/v1/model").json()
    assert model["ready"] and model["precision"] == "int8"
    assert model["card"]["quantization"]["source_sha256"]
    body = client.post("/v1/segment", files=files_of(**scene_files)).json()
    assert body["n_objects"] >= 5 and body["model"]["precision"] == "int8"


def test_eval_writes_the_gate_into_the_quantized_card(
    quantized: Path, tmp_path: Path, make_client: Callable[..., Any]
) -> None:
    """`mmrnet eval --card` on the gate's split records the verdict; /v1/model reports it."""
    split = tmp_path / "test"  # the gate's split name, on the sample scene
    shutil.copytree(SAMPLE, split)
    folder = tmp_path / "models"
    shutil.copytree(quantized.parent, folder)
    for name in ("float", "int8"):
        card = folder / f"{name}.json"
        argv = ["eval", "--onnx", str(folder / f"{name}.onnx"), "--data", str(split)]
        assert main([*argv, "--out", str(tmp_path / name), "--card", str(card)]) == 0
    int8_card = json.loads((folder / "int8.json").read_text())
    float_card = json.loads((folder / "float.json").read_text())
    int8_card["quantization"]["float_evaluation"] = float_card["evaluation"]
    (folder / "int8.json").write_text(json.dumps(int8_card))
    argv = ["eval", "--onnx", str(folder / "int8.onnx"), "--data", str(split)]
    assert main([*argv, "--out", str(tmp_path / "again"), "--card", str(folder / "int8.json")]) == 0
    gate = json.loads((folder / "int8.json").read_text())["quantization"]["quality_gate"]
    assert gate["split"] == "test" and set(gate["mask_ap_drop"]) == {
        "fused",
        "rgb_only",
        "depth_only",
    }
    client = make_client(model_path=folder / "int8.onnx", safety_policy="mc")  # no risk model
    summary = client.get("/v1/model").json()["card"]
    assert summary["quantization"]["quality_gate_passed"] is gate["passed"]


def test_only_a_model_with_group_norm_is_re_exported_before_quantizing() -> None:
    # EfficientNet-Lite models have no GroupNorm form to re-export: recovering their weights from
    # the folded graph failed (a convolution's bias paired twice), so quantize uses the file.
    assert ModelConfig().has_group_norm  # the ResNet-18 models up to 0.4.2
    assert not model_config("gated", "efficientnet_lite0", (240, 320)).has_group_norm
