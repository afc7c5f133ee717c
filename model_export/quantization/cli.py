"""Quantize an exported model to INT8 (onnxruntime static quantization, QDQ) with its card.

Weights are quantized per output channel (int8), activations per tensor (uint8) from ranges
observed on calibration scenes fed through the project's own preprocessing
(``BinPickingDataset``), in every input condition the service sends: both modalities, RGB
alone and depth alone (the missing input as the zeros ``OnnxModel.run`` feeds). Only
convolutions (and the mask head's transposed one) and the box head's fully connected layers
are quantized; the GroupNorms, gates, RoIAlign and box decoding stay in float. By default the
weights are re-exported with torch's GroupNorm form first (``--group-norm``). ``--float-nodes``
keeps more in float by node-name prefix. Why this split (README, "INT8"): quantizing
GroupNorm's statistics and affine too dropped the fused mask AP from 49.6 to 13.1 on 60 test
scenes.

The quantized model's card starts as a copy of the float model's (same weights, same training
record) with a ``quantization`` section; ``mmrnet eval --card`` then adds its own evaluation,
and the card shows it beside the float model's with the quality gate's verdict
(``model_export.quantization.gate``).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from model_export.data.dataset import BinPickingDataset, Sample
from model_export.export.card import write_card
from model_export.model.config import ModelConfig
from model_export.quantization.gate import GATE_SPLIT
from service.contract import CONDITIONS
from service.inference.provenance import file_sha256
from service.inference.session import DEPTH_INPUT, PRESENCE_INPUT, RGB_INPUT

OP_TYPES = ("Conv", "ConvTranspose", "Gemm")
# onnxruntime's CalibrationMethod member for the activation ranges (why min-max: quantize()).
CALIBRATION_METHOD = "MinMax"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--onnx", required=True, type=Path, help="the float model to quantize")
    parser.add_argument("--out", required=True, type=Path, help="output .onnx path")
    parser.add_argument(
        "--calibration",
        required=True,
        type=Path,
        nargs="+",
        help="splits whose scenes give the ranges (a shifted one too: ranges move with light)",
    )
    parser.add_argument(
        "--calibration-scenes", type=int, default=16, help="scenes used from each split"
    )
    parser.add_argument(
        "--group-norm",
        choices=["torch", "as-exported"],
        default="torch",
        help="torch: quantize the weights re-exported with torch's GroupNorm form (one consumer "
        "per activation: faster in INT8); as-exported: quantize the file's own graph, which is "
        "what a model without GroupNorm always gets",
    )
    parser.add_argument(
        "--float-nodes",
        nargs="*",
        default=[],
        metavar="PREFIX",
        help="keep nodes whose name starts with one of these in float (e.g. /roi_heads/)",
    )
    parser.add_argument(
        "--gate-split",
        default=GATE_SPLIT,
        help="the split whose evaluation gates the INT8 model against its float source (a "
        "cell's release gates on its held-out frames)",
    )


def run(args: argparse.Namespace) -> int:
    source_card = args.onnx.with_suffix(".json")
    if not source_card.is_file():
        raise SystemExit(f"{args.onnx} has no card {source_card}: export it with `mmrnet export`")
    float_card = json.loads(source_card.read_text())
    if float_card.get("sha256") != file_sha256(args.onnx):
        raise SystemExit(f"{source_card} does not describe {args.onnx} (sha256 differs)")

    from tqdm import tqdm

    start = time.perf_counter()
    size = input_size(float_card)
    config = ModelConfig(**float_card["model"])
    # A dynamic-input model is calibrated on scenes at their own shape, as it is served.
    splits = [
        BinPickingDataset(d, size, limit=args.calibration_scenes, short_side=config.short_side)
        for d in args.calibration
    ]
    # Counted in scenes: a scene whose depth the service would refuse gives fewer feeds.
    samples = tqdm(
        (scenes[i] for scenes in splits for i in range(len(scenes))),
        total=sum(len(scenes) for scenes in splits),
        desc="calibration",
        unit="scene",
    )
    feeds = (feed for sample in samples for feed in sample_feeds(sample))
    with tempfile.TemporaryDirectory() as tmp:
        graph = args.onnx
        # A model without GroupNorm (EfficientNet-Lite trunks, no FPN norm) has no other form.
        if args.group_norm == "torch" and config.has_group_norm:
            graph = Path(tmp) / "torch_group_norm.onnx"
            export_torch_group_norm(args.onnx, float_card, graph)
        excluded = quantize(
            graph, args.out, feeds, tuple(args.float_nodes), metadata_from=args.onnx
        )
    samples.close()
    card = quantized_card(
        float_card,
        args.out,
        {
            "command": args.command_line,
            "source": {"file": args.onnx.name, "sha256": float_card["sha256"]},
            "calibration": {
                str(d): len(scenes) for d, scenes in zip(args.calibration, splits, strict=True)
            },
            "method": CALIBRATION_METHOD.lower(),
            "group_norm": args.group_norm,
            "op_types": list(OP_TYPES),
            "float_nodes": list(args.float_nodes),
            "gate_split": args.gate_split,
            "float_node_count": len(excluded),
            "wall_time_s": round(time.perf_counter() - start, 1),
        },
    )
    card_path = args.out.with_suffix(".json")
    write_card(card, card_path)
    print(f"wrote {args.out} ({card['size_mib']} MiB) and {card_path}; evaluate it with")
    print(f"  mmrnet eval --onnx {args.out} --data data/test ... --card {card_path}")
    return 0


def input_size(card: dict[str, Any]) -> tuple[int, int]:
    """The model's input (height, width), from its card."""
    return card["model"]["input_height"], card["model"]["input_width"]


def calibration_feeds(scenes: BinPickingDataset) -> Iterator[dict[str, np.ndarray]]:
    """The model's inputs for each of ``scenes``, once per input condition the service would
    run it in."""
    for i in range(len(scenes)):
        yield from sample_feeds(scenes[i])


def sample_feeds(sample: Sample) -> Iterator[dict[str, np.ndarray]]:
    """The model's inputs for one scene, once per input condition the service would run it in."""
    for condition in CONDITIONS:
        has_rgb, has_depth = condition.presence
        if has_depth and not sample.depth_usable:  # the service would not send it either
            continue
        yield {
            RGB_INPUT: (sample.rgb if has_rgb else np.zeros_like(sample.rgb))[None],
            DEPTH_INPUT: (sample.depth if has_depth else np.zeros_like(sample.depth))[None],
            PRESENCE_INPUT: np.asarray(condition.presence, np.float32),
        }


def export_torch_group_norm(onnx_path: Path, card: dict[str, Any], out: Path) -> None:
    """``onnx_path``'s weights (recovered exactly from the file) re-exported to ``out`` with
    GroupNorm in torch's own form (``model.norm.torch_onnx_form``): the same function, within
    float noise, whose activations each have one consumer, so that onnxruntime dequantizes
    each once (MC-scored INT8 1.19x float, against 1.11x from our form: bench_model)."""
    from model_export.checkpoint.weights import recover_state_dict
    from model_export.export.graph import export_onnx
    from model_export.model import ModelConfig, build_model
    from model_export.model.norm import torch_onnx_form

    model = build_model(ModelConfig(**card["model"]))
    model.load_state_dict(recover_state_dict(onnx_path, card["model"]))
    with torch_onnx_form():
        export_onnx(model.eval(), out, card["passes"], card["name"], card["version"])


def quantize(
    source: Path,
    out: Path,
    feeds: Iterable[dict[str, np.ndarray]],
    float_prefixes: Sequence[str],
    metadata_from: Path | None = None,
) -> list[str]:
    """Write the QDQ-quantized ``source`` to ``out`` with the metadata of ``metadata_from``
    (default: ``source``) and ``quantization``; returns the nodes kept in float.

    Activation ranges are min-max over the calibration feeds: onnxruntime's histogram methods
    (percentile, entropy) fail on a graph whose outputs vary in size from feed to feed, as the
    detections do (onnxruntime issue #18792: ``np.asarray`` of differently shaped batches).
    """
    import onnx
    from onnxruntime.quantization import (
        CalibrationDataReader,
        CalibrationMethod,
        QuantFormat,
        QuantType,
        quantize_static,
    )
    from onnxruntime.quantization.shape_inference import quant_pre_process

    class Reader(CalibrationDataReader):
        def __init__(self) -> None:
            self.feeds = iter(feeds)

        def get_next(self) -> dict[str, np.ndarray] | None:
            return next(self.feeds, None)

    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        prepared = Path(tmp) / "prepared.onnx"
        # Shape inference and constant folding first, as onnxruntime's quantization asks;
        # symbolic shape inference is skipped: the detections' counts are data-dependent.
        quant_pre_process(str(source), str(prepared), skip_symbolic_shape=True)
        graph = onnx.load(str(prepared)).graph
        excluded = [n.name for n in graph.node if n.name.startswith(tuple(float_prefixes))]
        quantize_static(
            str(prepared),
            str(out),
            Reader(),
            quant_format=QuantFormat.QDQ,
            per_channel=True,
            activation_type=QuantType.QUInt8,
            weight_type=QuantType.QInt8,
            op_types_to_quantize=list(OP_TYPES),
            nodes_to_exclude=excluded,
            calibrate_method=CalibrationMethod[CALIBRATION_METHOD],
            calibration_providers=["CPUExecutionProvider"],
        )
    # The float model's metadata (name, version, input size, passes) is the service's contract.
    proto = onnx.load(str(out))
    source_proto = onnx.load(str(metadata_from or source), load_external_data=False)
    del proto.metadata_props[:]
    proto.metadata_props.extend(source_proto.metadata_props)
    proto.metadata_props.add(key="quantization", value="int8-qdq")
    onnx.save(proto, str(out))
    return excluded


def quantized_card(float_card: dict[str, Any], out: Path, record: dict[str, Any]) -> dict[str, Any]:
    """The quantized model's card: the float card's training record, its own file, no
    evaluation yet, and the float model's evaluation kept for the side-by-side."""
    return {
        **float_card,
        "file": out.name,
        "sha256": file_sha256(out),
        "size_mib": round(out.stat().st_size / 2**20, 2),
        "onnx_parity": None,  # measured against eager torch for the float file only
        "evaluation": {},
        # Measured per file: `mmrnet fit-risk` / `mmrnet geometry-eval --onnx` this one.
        "pick_risk": None,
        "geometry_3d": None,
        # The float16 weights reproduce the float source, not this file.
        "weights": None,
        "quantization": {**record, "float_evaluation": float_card.get("evaluation") or {}},
    }
