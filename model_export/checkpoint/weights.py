"""Weights to warm-start training from: recovered from an ONNX export, or a compact file.

Trainer checkpoints (``training.loop``) hold optimizer and run state and are not committed; an
ONNX export is, but cannot be trained. ``recover_state_dict`` turns an export back into its
``state_dict`` (the bundled model's checkpoint is gone); ``save_weights`` writes weights alone,
in float16, small enough to commit and safe to load (``torch.load(weights_only=True)``).
"""

from __future__ import annotations

import contextlib
import json
import tempfile
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from model_export.checkpoint.meta import card_segments
from model_export.export.graph import export_onnx
from model_export.model import ModelConfig, build_model
from model_export.model.fusion import SoftGateFusion
from model_export.model.norm import torch_onnx_form

FORMAT = "mmrnet-weights-1"
StateDict = dict[str, torch.Tensor]


def recover_state_dict(onnx_path: str | Path, config: ModelConfig | Mapping[str, Any]) -> StateDict:
    """The torch ``state_dict`` that ``onnx_path`` was exported from, for the model ``config``.

    Constant folding strips most initializers of their torch names (``onnx::Mul_N``), so a
    probe model with distinct random parameters is exported the same way (the file's passes;
    GroupNorm in the form the file has: torch's own, Reshape -> InstanceNormalization ->
    Reshape -> Mul -> Add, as 0.2.0 was exported, or ``norm.py``'s); each probe initializer
    is paired with the one in the same place of ``onnx_path`` and traced back to its
    parameter by exact value. The soft gates export only ``gate_rgb - gate_depth``
    (``fusion.py``): the difference goes to the RGB gate, zeros to the depth gate, which
    computes the same. ``ValueError`` if the graphs differ or a
    parameter is not recovered.
    """
    import onnx
    from onnx import numpy_helper

    config = config if isinstance(config, ModelConfig) else ModelConfig(**config)
    target = onnx.load(str(onnx_path))
    # 0.2.0 has torch's GroupNorm form (InstanceNormalization); later exports the faster one.
    torch_form = any(n.op_type == "InstanceNormalization" for n in target.graph.node)
    meta = {p.key: p.value for p in target.metadata_props}
    passes = tuple(meta.get("passes", "fused,rgb,depth").split(","))
    probe_model = build_model(config).eval()
    generator = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for p in probe_model.parameters():
            p.copy_(torch.randn(p.shape, generator=generator) * 0.05)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "probe.onnx"
        with torch_onnx_form() if torch_form else contextlib.nullcontext():
            export_onnx(probe_model, path, passes, "probe", "0")
        probe = onnx.load(str(path))

    # What an initializer can be: a parameter, or a soft gate's weight or bias difference.
    candidates = {_key(p): (name,) for name, p in probe_model.named_parameters()}
    for prefix, module in probe_model.named_modules():
        if isinstance(module, SoftGateFusion):
            for j, (rgb, depth) in enumerate(module.gates):
                for field in ("weight", "bias"):
                    names = tuple(f"{prefix}.gates.{j}.{m}.{field}" for m in (0, 1))
                    candidates[_key(getattr(rgb, field) - getattr(depth, field))] = names

    probe_values = {i.name: numpy_helper.to_array(i) for i in probe.graph.initializer}
    target_values = {i.name: numpy_helper.to_array(i) for i in target.graph.initializer}
    shapes = {name: p.shape for name, p in probe_model.named_parameters()}
    state: StateDict = {}
    for probe_name, target_name in _paired_initializers(probe.graph, target.graph):
        names = candidates.get(_key(probe_values[probe_name]))
        if names is None:
            continue  # a constant of the graph (anchors, shapes), not a parameter
        value = target_values[target_name]
        if value.shape != probe_values[probe_name].shape:
            raise ValueError(f"{target_name} has shape {value.shape}, unlike {names[0]}")
        tensor = torch.from_numpy(value.copy()).reshape(shapes[names[0]])
        for name, t in zip(names, (tensor, torch.zeros_like(tensor)), strict=False):
            if name in state and not torch.equal(state[name], t):
                raise ValueError(f"{name}: two different values in {onnx_path}")
            state[name] = t
    missing = sorted(set(probe_model.state_dict()) - set(state))
    if missing:
        raise ValueError(f"not recovered from {onnx_path}: {missing}")
    return {k: state[k] for k in probe_model.state_dict()}


def _key(value: torch.Tensor | np.ndarray) -> bytes:
    """A tensor's float32 bytes: equal values in any shape give equal keys."""
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    return np.ascontiguousarray(value, np.float32).tobytes()


def _paired_initializers(probe: Any, target: Any) -> Iterator[tuple[str, str]]:
    """(probe initializer, target initializer) in the same place of the two graphs.

    The graphs are matched from their outputs back to their inputs, node by node (same op,
    inputs paired by position), so nodes listed in another order still pair (0.2.0 computes
    the gate map after the heads, the current code before). The exporter replaces an
    initializer equal to an earlier one by an Identity of it (in 0.2.0 each downsample
    GroupNorm bias equals its block's bn2 bias: both start at zero and get the same gradient
    through the residual sum): such an Identity is resolved to the initializer it copies.
    """
    probe_names, probe_producer, probe_alias = _index(probe)
    target_names, target_producer, target_alias = _index(target)
    if [x.name for x in probe.output] != [y.name for y in target.output]:
        raise ValueError("the ONNX graphs have different outputs")
    stack = [(x.name, x.name) for x in probe.output]
    seen: dict[str, str] = {}
    while stack:
        x, y = stack.pop()
        x, y = probe_alias.get(x, x), target_alias.get(y, y)
        if x in seen:  # a value read by several nodes: walked once
            if seen[x] != y:
                raise ValueError(f"{x} pairs with both {seen[x]} and {y}")
            continue
        seen[x] = y
        if x in probe_names:
            if y not in target_names:
                raise ValueError(f"{y} is not an initializer where the probe has {x}")
            yield x, y
            continue
        a, b = probe_producer.get(x), target_producer.get(y)
        if a is None or b is None:  # graph inputs (or empty optional inputs)
            if (a is None) != (b is None) or x != y:
                raise ValueError(f"graph inputs differ: {x} and {y}")
            continue
        subs_a, subs_b = _subgraphs(a), _subgraphs(b)
        if (a.op_type, len(a.input), len(subs_a)) != (b.op_type, len(b.input), len(subs_b)):
            raise ValueError(f"node {b.name} ({b.op_type}) does not match {a.name} ({a.op_type})")
        stack += zip(a.input, b.input, strict=True)
        for sub_a, sub_b in zip(subs_a, subs_b, strict=True):  # If branches
            stack += ((u.name, v.name) for u, v in zip(sub_a.output, sub_b.output, strict=True))


def _index(graph: Any) -> tuple[set[str], dict[str, Any], dict[str, str]]:
    """Initializer names, the node making each value, and Identity copies of initializers."""
    names = {i.name for i in graph.initializer}
    producer: dict[str, Any] = {}
    alias: dict[str, str] = {}
    stack = [graph]
    while stack:
        for node in stack.pop().node:
            source = alias.get(node.input[0], node.input[0]) if node.input else ""
            if node.op_type == "Identity" and source in names:
                alias[node.output[0]] = source
            producer.update((out, node) for out in node.output)
            stack += _subgraphs(node)
    return names, producer, alias


def _subgraphs(node: Any) -> list[Any]:
    """A node's subgraphs (an If node's branches)."""
    return [g for a in node.attribute for g in ([a.g] if a.HasField("g") else a.graphs)]


def round_to_float16(model: torch.nn.Module) -> None:
    """Round every floating parameter and buffer to float16 precision, in place (kept float32).

    An export made after this is reproduced exactly by the float16 weights file.
    """
    with torch.no_grad():
        for tensor in [*model.parameters(), *model.buffers()]:
            if tensor.is_floating_point():
                tensor.copy_(tensor.half().float())


def save_weights(
    state_dict: Mapping[str, torch.Tensor],
    path: str | Path,
    metadata: dict[str, Any],
    config: ModelConfig | Mapping[str, Any],
) -> None:
    """Write weights only, floats as float16 (half the size; warm-starting tolerates it)."""
    config = config.to_dict() if isinstance(config, ModelConfig) else dict(config)
    half = {
        k: (v.detach().cpu().half() if v.is_floating_point() else v.detach().cpu()).contiguous()
        for k, v in state_dict.items()
    }
    overflow = [k for k, v in half.items() if v.is_floating_point() and not v.isfinite().all()]
    if overflow:
        raise ValueError(f"not finite in float16: {overflow}")
    payload = {"format": FORMAT, "config": config, "metadata": dict(metadata), "state_dict": half}
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    torch.save(payload, str(path))


def load_weights(path: str | Path) -> tuple[StateDict, dict[str, Any], dict[str, Any]]:
    """(state_dict in float32, model config dict, metadata) from a ``save_weights`` file."""
    payload = torch.load(str(path), map_location="cpu", weights_only=True)
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise ValueError(f"{path} is not an {FORMAT} weights file")
    return _float32(payload["state_dict"]), payload["config"], payload["metadata"]


def _float32(state: Mapping[str, torch.Tensor]) -> StateDict:
    return {k: v.float() if v.is_floating_point() else v for k, v in state.items()}


def load_init_weights(path: str | Path) -> tuple[StateDict, dict[str, Any], dict[str, Any]]:
    """(state_dict, model config dict, metadata) to warm-start training from.

    ``path``: a trainer checkpoint (``last.pt``: its EMA weights where it has them), a
    ``save_weights`` file, or an ``.onnx`` export (recovered; config from the model card beside
    it, else from the ONNX metadata, which names only the variant, input size and score
    threshold). ``metadata["source"]`` says where the weights came from and
    ``metadata["segments"]`` lists the training segments behind them, where known.
    """
    path = Path(path)
    if path.suffix == ".onnx":
        card_path = path.with_suffix(".json")
        card = json.loads(card_path.read_text()) if card_path.is_file() else {}
        if "model" in card:
            config, origin = card["model"], f"card {card_path.name}"
        else:
            import onnx

            meta = {p.key: p.value for p in onnx.load(str(path)).metadata_props}
            config = {"variant": meta["variant"], "score_threshold": float(meta["score_threshold"])}
            config |= {k: int(meta[k]) for k in ("input_height", "input_width")}
            origin = "ONNX metadata"
        config = ModelConfig(**config).to_dict()
        metadata = {
            "source": f"recovered from {path} ({origin})",
            "segments": card_segments(card),
        }
        return recover_state_dict(path, config), config, metadata
    # Trainer checkpoints hold only tensors and plain values: weights_only loading works.
    payload = torch.load(str(path), map_location="cpu", weights_only=True)
    if isinstance(payload, dict) and payload.get("format") == FORMAT:
        return _float32(payload["state_dict"]), payload["config"], payload["metadata"]
    if isinstance(payload, dict) and "model" in payload and "config" in payload:
        metadata = {
            "source": f"checkpoint {path} (step {payload.get('step')})",
            "segments": payload.get("segments", []),
        }
        return _float32(payload.get("ema", payload["model"])), payload["config"], metadata
    raise ValueError(f"{path}: neither a trainer checkpoint, a weights file nor an ONNX export")
