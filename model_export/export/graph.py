"""A trained model as ONNX (TorchScript exporter, opset 17, batch 1), and its parity check.

The graph takes ``rgb``, ``depth`` and ``presence`` and returns the detections of the fused
pass and both unimodal passes, computed from one run of each backbone, plus the fused pass's
gate weights (docs/contracts.md, section 3). Outputs are named by ``service.contract``.
torch and onnx are imported by the functions that use them.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from model_export.common.conditions import condition_of
from model_export.data.dataset import BinPickingDataset
from model_export.evaluation.metrics import presence_of
from model_export.evaluation.predict import OnnxPredictor, TorchPredictor
from service.contract import CONDITIONS, GATE_OUTPUT, INPUT_NAMES, Condition, output_names
from service.perception.letterbox import INPUT_STRIDE
from service.perception.preprocess import METADATA_KEY, PreprocessParams

if TYPE_CHECKING:
    import torch

    from model_export.model import MMRNet

OPSET = 17
MASK_SIZE = 28


def export_graph(model: MMRNet, conditions: Sequence[Condition]) -> torch.nn.Module:
    """The exported module: backbones once, fusion per pass, heads on the passes batched."""
    import torch

    passes = tuple(conditions)

    class ExportGraph(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.model = model

        def forward(
            self, rgb: torch.Tensor, depth: torch.Tensor, presence: torch.Tensor
        ) -> tuple[torch.Tensor, ...]:
            p = presence[None]
            features = self.model.extract(rgb, depth, p)
            detections, gate_map = self.model.detect_passes(
                features, p, tuple(rgb.shape[-2:]), passes
            )
            outputs: list[torch.Tensor] = []
            for d in detections.values():
                outputs += [d["boxes"], d["scores"], d["masks"][:, 0]]
            if gate_map is not None:
                outputs.append(gate_map)
            return tuple(outputs)

    return ExportGraph().eval()


def graph_outputs(model: MMRNet, conditions: Sequence[Condition]) -> list[str]:
    """The graph's output names: each condition's pass, then the gate map of a gated model."""
    names = list(output_names(tuple(conditions)))
    if model.config.variant == "gated":
        names.append(GATE_OUTPUT)
    return names


def export_onnx(
    model: MMRNet, out: Path, passes: Sequence[Condition | str], name: str, version: str
) -> None:
    """Export ``model`` running ``passes`` (conditions, or their ONNX prefixes) to ``out``.

    A pretrained trunk's frozen BatchNorm is folded into its convolutions first (the graph has
    no normalisation node in the trunks); a model of dynamic input size gets a graph whose
    height and width are free (``input_stride`` in the metadata says what they must divide by).
    """
    import onnx
    import torch

    c = model.config
    conditions = tuple(condition_of(p) for p in passes)
    if c.pretrained:
        from model_export.model.efficientnet_lite import fold_batchnorm

        model = fold_batchnorm(copy.deepcopy(model))
    graph = export_graph(model, conditions)
    inputs = (
        torch.zeros(1, 3, c.input_height, c.input_width),
        torch.zeros(1, 1, c.input_height, c.input_width),
        torch.ones(2),
    )
    names = graph_outputs(model, conditions)
    counts = {
        n: f"n_{condition.onnx_prefix}"
        for condition in conditions
        for n in output_names((condition,))
    }
    dynamic_axes: dict[str, dict[int, str]] = {n: {0: count} for n, count in counts.items()}
    if c.dynamic_input:
        dynamic_axes |= {n: {2: "height", 3: "width"} for n in INPUT_NAMES[:2]}
    out.parent.mkdir(parents=True, exist_ok=True)
    torch.onnx.export(
        graph,
        inputs,
        str(out),
        dynamo=False,
        opset_version=OPSET,
        input_names=list(INPUT_NAMES),
        output_names=names,
        dynamic_axes=dynamic_axes,
    )
    proto = onnx.load(str(out))
    metadata = {
        "name": name,
        "version": version,
        "variant": c.variant,
        "input_height": str(c.input_height),
        "input_width": str(c.input_width),
        # Dynamic input: the short side the model was trained at is input_height's, the
        # upload's aspect ratio is kept, and the size is padded to a multiple of input_stride.
        **({"input_stride": str(INPUT_STRIDE)} if c.dynamic_input else {}),
        "mask_size": str(MASK_SIZE),
        "score_threshold": str(c.score_threshold),
        # The graph's passes by their ONNX prefixes, as deployed models have them.
        "passes": ",".join(condition.onnx_prefix for condition in conditions),
        # What training fed the model (BinPickingDataset's default): the service preprocesses
        # with it. Sorted compact JSON, so the same model exports to the same bytes.
        METADATA_KEY: PreprocessParams().to_json(),
    }
    del proto.metadata_props[:]
    for key, value in metadata.items():
        proto.metadata_props.add(key=key, value=value)
    onnx.save(proto, str(out))


def verify_parity(model: MMRNet, onnx_path: Path, data: Path, scenes: int) -> dict[str, Any]:
    """Largest onnxruntime-vs-eager differences over scenes x input conditions."""
    c = model.config
    eager, onnx = TorchPredictor(model), OnnxPredictor(onnx_path)
    dataset = BinPickingDataset(
        data, (c.input_height, c.input_width), limit=scenes, short_side=c.short_side
    )
    worst = {"boxes_px": 0.0, "scores": 0.0, "masks": 0.0, "count_mismatches": 0}
    for i in range(len(dataset)):
        sample = dataset[i]
        for condition in CONDITIONS:
            presence = presence_of(condition)
            a = eager(sample.rgb, sample.depth, presence)
            b = onnx(sample.rgb, sample.depth, presence)
            for key, det in a.passes.items():
                other = b.passes[key]
                if len(det.scores) != len(other.scores):
                    worst["count_mismatches"] += 1
                    continue
                if len(det.scores):
                    for field, x, y in (
                        ("boxes_px", det.boxes, other.boxes),
                        ("scores", det.scores, other.scores),
                        ("masks", det.masks, other.masks),
                    ):
                        worst[field] = max(worst[field], float(np.abs(x - y).max()))
    return {"scenes": len(dataset), "data": str(data), "max_abs_diff": worst}
