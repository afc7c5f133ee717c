"""Export a trained checkpoint to ONNX (TorchScript exporter) and write its model card.

The graph takes ``rgb``, ``depth`` and ``presence`` and returns the detections of
the fused pass and both unimodal passes, computed from one run of each backbone,
plus the fused pass's gate weights (docs/contracts.md, section 3).
"""

from __future__ import annotations

import argparse
import hashlib
import json
from pathlib import Path
from typing import Any

OPSET = 17


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", required=True, type=Path, help="training checkpoint")
    parser.add_argument("--out", required=True, type=Path, help="output .onnx path")
    parser.add_argument(
        "--passes",
        choices=["all", "fused"],
        default="all",
        help="all: fused + RGB-only + depth-only (MC scoring); fused: the fused pass alone",
    )
    parser.add_argument("--name", help="model name (default: the output file's stem)")
    parser.add_argument("--version", default="0.1.0", help="model version")
    parser.add_argument(
        "--verify",
        type=Path,
        metavar="DATA",
        help="compare onnxruntime with eager torch on scenes of this split; record it in the card",
    )
    parser.add_argument("--verify-scenes", type=int, default=5, help="scenes used by --verify")
    add_test_time_arguments(parser)


def add_test_time_arguments(parser: argparse.ArgumentParser) -> None:
    """Inference-only settings (defaults: the checkpoint's), shared by export, eval and bench."""
    parser.add_argument(
        "--test-proposals",
        type=int,
        help="RPN proposals kept after NMS (default: the checkpoint's)",
    )
    parser.add_argument(
        "--test-pre-nms",
        type=int,
        help="RPN proposals per level before NMS (default: the checkpoint's)",
    )


def test_time_overrides(args: argparse.Namespace) -> dict[str, int | None]:
    return {"rpn_post_nms_test": args.test_proposals, "rpn_pre_nms_test": args.test_pre_nms}


def run(args: argparse.Namespace) -> int:
    from model_export.training import load_checkpoint

    model, meta = load_checkpoint(args.checkpoint, test_time_overrides(args))
    passes = ("fused", "rgb", "depth") if args.passes == "all" else ("fused",)
    name = args.name or args.out.stem
    export_onnx(model, args.out, passes, name, args.version)
    card = model_card(model, meta, args.checkpoint, args.out, name, args.version, passes)
    card_path = args.out.with_suffix(".json")
    if card_path.exists():  # keep an earlier evaluation only if it measured this very file
        earlier = json.loads(card_path.read_text()).get("evaluation", {})
        if earlier.get("model_sha256") == card["sha256"]:
            card["evaluation"] = earlier
    if args.verify:
        card["onnx_parity"] = verify_parity(model, args.out, args.verify, args.verify_scenes)
        print(f"onnxruntime vs eager torch: {card['onnx_parity']}")
    write_card(card, card_path)
    print(f"wrote {args.out} ({args.out.stat().st_size / 2**20:.1f} MiB) and {card_path}")
    return 0


def export_graph(model, passes: tuple[str, ...]):
    """The exported module: backbones once, fusion per pass, heads on the passes batched."""
    import torch

    class ExportGraph(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.model = model

        def forward(self, rgb: torch.Tensor, depth: torch.Tensor, presence: torch.Tensor):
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


def output_names(model, passes: tuple[str, ...]) -> list[str]:
    names = [f"{p}_{k}" for p in passes for k in ("boxes", "scores", "masks")]
    if model.config.variant == "gated":
        names.append("gate_weights")
    return names


def export_onnx(model, out: Path, passes: tuple[str, ...], name: str, version: str) -> None:
    import onnx
    import torch

    c = model.config
    graph = export_graph(model, passes)
    inputs = (
        torch.zeros(1, 3, c.input_height, c.input_width),
        torch.zeros(1, 1, c.input_height, c.input_width),
        torch.ones(2),
    )
    names = output_names(model, passes)
    out.parent.mkdir(parents=True, exist_ok=True)
    torch.onnx.export(
        graph,
        inputs,
        str(out),
        dynamo=False,
        opset_version=OPSET,
        input_names=["rgb", "depth", "presence"],
        output_names=names,
        dynamic_axes={n: {0: f"n_{n.split('_')[0]}"} for n in names if n != "gate_weights"},
    )
    proto = onnx.load(str(out))
    metadata = {
        "name": name,
        "version": version,
        "variant": c.variant,
        "input_height": str(c.input_height),
        "input_width": str(c.input_width),
        "mask_size": "28",
        "score_threshold": str(c.score_threshold),
        "passes": ",".join(passes),
    }
    del proto.metadata_props[:]
    for key, value in metadata.items():
        proto.metadata_props.add(key=key, value=value)
    onnx.save(proto, str(out))


def verify_parity(model, onnx_path: Path, data: Path, scenes: int) -> dict[str, Any]:
    """Largest onnxruntime-vs-eager differences over scenes x presence configurations."""
    import numpy as np

    from model_export.data.dataset import BinPickingDataset
    from model_export.evaluate import CONDITION_PRESENCE
    from model_export.predict import OnnxPredictor, TorchPredictor

    c = model.config
    eager, onnx = TorchPredictor(model), OnnxPredictor(onnx_path)
    dataset = BinPickingDataset(data, (c.input_height, c.input_width), limit=scenes)
    worst = {"boxes_px": 0.0, "scores": 0.0, "masks": 0.0, "count_mismatches": 0}
    for i in range(len(dataset)):
        sample = dataset[i]
        for presence in CONDITION_PRESENCE.values():
            a, b = (
                eager(sample.rgb, sample.depth, presence),
                onnx(sample.rgb, sample.depth, presence),
            )
            for name, det in a.passes.items():
                other = b.passes[name]
                if len(det.scores) != len(other.scores):
                    worst["count_mismatches"] += 1
                    continue
                if len(det.scores):
                    worst["boxes_px"] = max(
                        worst["boxes_px"], float(np.abs(det.boxes - other.boxes).max())
                    )
                    worst["scores"] = max(
                        worst["scores"], float(np.abs(det.scores - other.scores).max())
                    )
                    worst["masks"] = max(
                        worst["masks"], float(np.abs(det.masks - other.masks).max())
                    )
    return {"scenes": len(dataset), "data": str(data), "max_abs_diff": worst}


def model_card(
    model, meta: dict[str, Any], checkpoint: Path, out: Path, name: str, version: str, passes
) -> dict[str, Any]:
    run_dir = checkpoint.parent
    run_info = (
        json.loads((run_dir / "run.json").read_text()) if (run_dir / "run.json").exists() else {}
    )
    settings = meta.get("settings", {})
    return {
        "name": name,
        "version": version,
        "file": out.name,
        "sha256": file_sha256(out),
        "size_mib": round(out.stat().st_size / 2**20, 2),
        "variant": model.config.variant,
        "dynamic_ensemble": settings.get("dynamic_ensemble"),
        "model": model.config.to_dict(),
        "parameters_m": round(sum(p.numel() for p in model.parameters()) / 1e6, 2),
        "passes": list(passes),
        "onnx_opset": OPSET,
        "training": {
            "command": run_info.get("command"),
            "data": run_info.get("data", {}),
            "train_scenes": run_info.get("train_scenes"),
            "steps": meta.get("step"),
            "batch_size": settings.get("batch_size"),
            "seed": settings.get("seed"),
            "wall_time_s": round(meta.get("elapsed_s", 0.0)),
            # False for a snapshot of a run still in progress (its schedule not finished).
            "complete": meta.get("step", 0) >= settings.get("steps", 0)
            or meta.get("elapsed_s", 0.0) >= (settings.get("time_budget_s") or float("inf")),
            "hardware": meta.get("hardware"),
        },
        "evaluation": {},
    }


def file_sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def write_card(card: dict[str, Any], path: Path) -> None:
    """Write the card JSON and its rendered Markdown beside it."""
    path.write_text(json.dumps(card, indent=2) + "\n")
    path.with_suffix(".md").write_text(render_card(card))


def render_card(card: dict[str, Any]) -> str:
    t = card["training"]
    lines = [
        f"# Model card: {card['name']} {card['version']}",
        "",
        f"- Variant: `{card['variant']}` (dynamic ensemble: {card['dynamic_ensemble']}), "
        f"{card['parameters_m']} M parameters, ONNX opset {card['onnx_opset']}, "
        f"{card['size_mib']} MiB",
        f"- Input: {card['model']['input_height']}x{card['model']['input_width']}, "
        f"backbone ResNet-{card['model']['backbone_depth']} to layer3 (GroupNorm), x2",
        f"- Passes: {', '.join(card['passes'])}",
        f"- Training command: `{t['command']}`",
        f"- Data: {json.dumps(t['data'])}; {t['train_scenes']} training scenes",
        f"- Steps: {t['steps']} x batch {t['batch_size']}, seed {t['seed']}, "
        f"wall time {t['wall_time_s'] / 3600:.2f} h on {t['hardware']}"
        + ("" if t.get("complete", True) else " (a snapshot: the run's schedule was not finished)"),
        f"- sha256: `{card['sha256']}`",
        f"- onnxruntime vs eager torch: {json.dumps(card.get('onnx_parity'))}",
        "",
        "## Evaluation (`mmrnet eval`)",
        "",
    ]
    evaluation = card.get("evaluation") or {}
    if not evaluation:
        lines.append("Not evaluated yet.")
    else:
        lines += [f"Command: `{evaluation['command']}`", ""]
    for split, result in evaluation.get("splits", {}).items():
        lines += [
            f"### {split} ({result['num_scenes']} scenes)",
            "",
            "| condition | box AP | mask AP |",
            "|---|---|---|",
        ]
        for condition, ap in result["ap"].items():
            lines.append(f"| {condition} | {ap['box_ap']:.1f} | {ap['mask_ap']:.1f} |")
        mc = result.get("mc") or {}
        if mc.get("image_mask") is not None:
            lines += [
                "",
                f"Image MC score: box {mc['image_box']:.3f}, mask {mc['image_mask']:.3f}",
                "",
            ]
    return "\n".join(lines) + "\n"
