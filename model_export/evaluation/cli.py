"""Evaluate a model: COCO box/mask AP per input condition, and MC scores.

Conditions are the contract's (``service.contract.Condition``): ``fused`` (both inputs),
``rgb_only`` (depth off) and ``depth_only`` (RGB off), the paper's Table 2. AP is computed by
pycocotools' COCOeval; the MC score by the service's own data plane
(``model_export.evaluation.metrics``).
"""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from model_export.checkpoint.meta import add_test_time_arguments, test_time_overrides
from model_export.common.conditions import unimodal
from model_export.common.plain import to_plain
from model_export.data.dataset import BinPickingDataset
from model_export.evaluation.metrics import EvalReport, Predictor, evaluate_split
from model_export.evaluation.predict import OnnxPredictor, TorchPredictor
from model_export.export.card import file_sha256, write_card
from model_export.quantization.gate import gate_record
from service.contract import CONDITIONS, MODALITIES, Condition
from service.perception.risk import RiskModel, risk_path_beside

REPORT = """\
# Evaluation of `{model}`

Command: `{command}`. MC uses detections with score >= {score_threshold}. AP is COCO \
AP@[.5:.95] x100 (pycocotools).

| split | scenes | box AP {fused} | {mask_ap_columns} | image MC box | image MC mask | \
frames guarded |
|---|---|---|{mask_ap_rules}---|---|---|
{split_rows}

{guard_note}

## MC score (x100) per material, fused detections matched to ground truth (IoU >= 0.5)

| split | material | objects | MC box | MC mask | {modality_columns} |
|---|---|---|---|---|{modality_rules}
{material_rows}
"""
SPLIT_ROW = "| {name} | {scenes} | {box_ap} | {mask_aps} | {image_box} | {image_mask} | {guarded} |"
MATERIAL_ROW = "| {name} | {material} | {objects} | {box} | {mask} | {per_modality} |"


def load_predictor(
    checkpoint: Path | None,
    onnx: Path | None,
    threads: int,
    test_time: dict[str, Any] | None = None,
) -> tuple[Predictor, tuple[int, int], int | None, str]:
    """(predictor, model input size, trained short side of a dynamic-input model or None,
    description) for a checkpoint or ONNX file.

    ``test_time`` overrides inference-only settings of a checkpoint (an ONNX file has its own).
    """
    if checkpoint is not None:
        # torch: only for a checkpoint; evaluating an ONNX file needs only onnxruntime.
        import torch

        from model_export.checkpoint.load import load_checkpoint

        torch.set_num_threads(threads)
        model, _ = load_checkpoint(checkpoint, test_time)
        c = model.config
        size = (c.input_height, c.input_width)
        return TorchPredictor(model), size, c.short_side, str(checkpoint)
    predictor = OnnxPredictor(onnx, threads)
    info = predictor.model.info
    return predictor, (info.input_height, info.input_width), info.dynamic_short_side, str(onnx)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", required=True, type=Path, nargs="+", help="split directories")
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--checkpoint", type=Path, help="a training checkpoint (last.pt)")
    source.add_argument("--onnx", type=Path, help="an exported ONNX model")
    parser.add_argument(
        "--out", type=Path, required=True, help="directory for JSON, Markdown, plots"
    )
    parser.add_argument("--limit", type=int, help="evaluate only the first N scenes of each split")
    parser.add_argument(
        "--score-threshold",
        type=float,
        default=0.5,
        help="detections at or above this take part in MC (the service's default)",
    )
    parser.add_argument(
        "--short-side",
        type=int,
        help="feed a dynamic-input model scenes at their own aspect ratio with this short side "
        "(default: the size it was trained at); a fixed-input model is always letterboxed",
    )
    parser.add_argument(
        "--risk",
        type=Path,
        help="a pick-risk model whose frame guard to measure (default: the --onnx model's "
        "<stem>.risk.json, if there)",
    )
    parser.add_argument("--card", type=Path, help="model card JSON to write the metrics into")
    parser.add_argument("--threads", type=int, default=2, help="CPU threads for inference")
    add_test_time_arguments(parser)


def run(args: argparse.Namespace) -> int:
    predictor, size, short_side, source = load_predictor(
        args.checkpoint, args.onnx, args.threads, test_time_overrides(args)
    )
    if args.short_side is not None:
        if short_side is None:
            raise SystemExit(
                f"{source} has a fixed input size {size}: --short-side needs a "
                "model of dynamic input size"
            )
        short_side = args.short_side
    image_mc_threshold = frame_guard_threshold(args.risk, args.onnx)
    args.out.mkdir(parents=True, exist_ok=True)
    splits = {}
    for root in args.data:
        dataset = BinPickingDataset(root, size, limit=args.limit, short_side=short_side)
        ev = evaluate_split(
            predictor,
            dataset,
            root.name,
            args.score_threshold,
            image_mc_threshold=image_mc_threshold,
        )
        splits[root.name] = ev.summary
        detections = [asdict(r) for r in ev.detections]
        (args.out / f"detections_{root.name}.json").write_text(json.dumps(detections))
    report = EvalReport(
        model=source,
        model_sha256=file_sha256(args.onnx) if args.onnx else None,
        command=args.command_line,
        score_threshold=args.score_threshold,
        splits=splits,
    )
    (args.out / "eval.json").write_text(json.dumps(to_plain(report), indent=2) + "\n")
    (args.out / "eval.md").write_text(render_markdown(report))
    plot_evaluation(report, args.out / "eval.png")
    print(render_markdown(report))
    if args.card:
        card = json.loads(args.card.read_text())
        card["evaluation"] = to_plain(report)
        if card.get("quantization"):  # the quantized model's gate, for the card and /v1/model
            card["quantization"]["quality_gate"] = gate_record(card)
        write_card(card, args.card)
        print(f"updated {args.card}")
    return 0


def frame_guard_threshold(risk: Path | None, onnx: Path | None) -> float | None:
    """The image mask MC below which the pick-risk model stops a frame: ``risk``'s, else that
    of the risk model beside ``onnx`` (as the service finds it), else None (not measured)."""
    if risk is None and onnx is not None:
        beside = risk_path_beside(onnx)
        risk = beside if beside.exists() else None
    return None if risk is None else RiskModel.load(risk).image_mc_threshold


def _fmt(value: float | None, scale: float = 1.0) -> str:
    return "n/a" if value is None else f"{value * scale:.1f}"


def render_markdown(report: EvalReport) -> str:
    split_rows = [
        SPLIT_ROW.format(
            name=name,
            scenes=r.num_scenes,
            box_ap=f"{r.ap[Condition.FUSED].box_ap:.1f}",
            mask_aps=" | ".join(f"{r.ap[c].mask_ap:.1f}" for c in CONDITIONS),
            image_box=_fmt(r.mc.image_box, 100),
            image_mask=_fmt(r.mc.image_mask, 100),
            guarded=_fmt(r.frame_guard and r.frame_guard.guarded, 100),
        )
        for name, r in report.splits.items()
    ]
    thresholds = {r.frame_guard.image_mc_threshold for r in report.splits.values() if r.frame_guard}
    material_rows = [
        MATERIAL_ROW.format(
            name=name,
            material=material,
            objects=m.objects,
            box=_fmt(m.box, 100),
            mask=_fmt(m.mask, 100),
            per_modality=" | ".join(_fmt(getattr(m, f"mask_{mod}"), 100) for mod in MODALITIES),
        )
        for name, r in report.splits.items()
        for material, m in r.mc.by_material.items()
    ]
    return REPORT.format(
        model=report.model,
        command=report.command,
        score_threshold=report.score_threshold,
        guard_note=(
            f"Frames guarded: the share (%) of frames with fused detections whose image mask MC "
            f"is below {thresholds.pop():.3f}, where the pick-risk model's frame guard blocks "
            "every pick."
            if thresholds
            else "Frames guarded: not measured (no pick-risk model)."
        ),
        fused=Condition.FUSED.label,
        mask_ap_columns=" | ".join(f"mask AP {c.label}" for c in CONDITIONS),
        mask_ap_rules="---|" * len(CONDITIONS),
        split_rows="\n".join(split_rows),
        modality_columns=" | ".join(f"mask MC {unimodal(m).label}" for m in MODALITIES),
        modality_rules="---|" * len(MODALITIES),
        material_rows="\n".join(material_rows),
    )


def plot_evaluation(report: EvalReport, path: Path) -> None:
    """Mask AP per condition and image MC per split, as grouped bars."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(report.splits)
    x = np.arange(len(names))
    fig, (ax_ap, ax_mc) = plt.subplots(1, 2, figsize=(11, 4))
    for i, condition in enumerate(CONDITIONS):
        values = [report.splits[n].ap[condition].mask_ap for n in names]
        ax_ap.bar(x + (i - 1) * 0.27, values, 0.27, label=condition.label)
    ax_ap.set(xticks=x, xticklabels=names, ylabel="mask AP", title="mask AP by input condition")
    ax_ap.legend()
    for i, kind in enumerate(("image_box", "image_mask")):
        values = [100 * (getattr(report.splits[n].mc, kind) or 0) for n in names]
        ax_mc.bar(x + (i - 0.5) * 0.4, values, 0.4, label=kind.replace("image_", "MC "))
    ax_mc.set(xticks=x, xticklabels=names, ylabel="image MC x100", title="MC score by split")
    ax_mc.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
