"""Evaluate a model: COCO box/mask AP per input condition, and MC scores.

Conditions follow the paper's Table 2: ``both`` inputs, ``rgb_off`` (depth only)
and ``depth_off`` (RGB only). AP is computed by pycocotools' COCOeval; the MC
score by ``service.perception.consistency``, the implementation the service runs.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from service.inference.session import PASS_PRESENCE

CONDITIONS = ("both", "rgb_off", "depth_off")
# With both inputs present, the unimodal passes *are* the fused pass under the other
# conditions (same graph, same presence), so one call yields all three conditions.
CONDITION_PASS = {"both": "fused", "rgb_off": "depth", "depth_off": "rgb"}
CONDITION_PRESENCE = {c: np.array(PASS_PRESENCE[CONDITION_PASS[c]], np.float32) for c in CONDITIONS}
GOOD_IOU = 0.5  # a fused detection is "good" if its best mask IoU with ground truth is >= this


def evaluate_ap(predictor, dataset, condition: str) -> dict[str, float]:
    """COCO AP (x100) of the fused pass under one condition, at the dataset's stored size."""
    results = []
    for index in range(len(dataset)):
        sample = dataset[index]
        prediction = predictor(sample.rgb, sample.depth, CONDITION_PRESENCE[condition])
        results.extend(coco_results(sample.image_id, prediction.passes["fused"], dataset, index))
    return coco_ap(dataset, results)


def pasted(det, dataset, index: int) -> tuple[np.ndarray, list[dict]]:
    """Boxes and RLE masks of one pass at the dataset's stored image size."""
    from service.perception.masks import encode_rle, paste_masks

    image = dataset.images[index]
    h, w = image["height"], image["width"]
    sy, sx = h / dataset.size[0], w / dataset.size[1]
    masks = paste_masks(det.boxes, det.masks, h, w, scale=(sy, sx))
    return det.boxes * np.array([sx, sy, sx, sy], np.float32), encode_rle(masks)


def coco_results(image_id: int, det, dataset, index: int) -> list[dict[str, Any]]:
    """Detections of one pass -> COCO result dicts at the stored image size."""
    boxes, rles = pasted(det, dataset, index)
    out = []
    for box, score, rle in zip(boxes, det.scores, rles, strict=True):
        x0, y0, x1, y1 = (float(v) for v in box)
        out.append(
            {
                "image_id": image_id,
                "category_id": 1,
                "bbox": [x0, y0, x1 - x0, y1 - y0],
                "score": float(score),
                "segmentation": rle,
            }
        )
    return out


def ground_truth(dataset):
    """A pycocotools COCO of the dataset's (possibly limited) images."""
    from pycocotools.coco import COCO

    ids = {im["id"] for im in dataset.images}
    gt = COCO()
    gt.dataset = {
        "images": dataset.images,
        "annotations": [a for a in dataset.coco["annotations"] if a["image_id"] in ids],
        "categories": dataset.coco["categories"],
    }
    with contextlib.redirect_stdout(io.StringIO()):
        gt.createIndex()
    return gt


def coco_ap(dataset, results: list[dict[str, Any]]) -> dict[str, float]:
    from pycocotools.cocoeval import COCOeval

    if not results:
        return {"box_ap": 0.0, "mask_ap": 0.0, "box_ap50": 0.0, "mask_ap50": 0.0}
    gt = ground_truth(dataset)
    out = {}
    with contextlib.redirect_stdout(io.StringIO()):
        dt = gt.loadRes(results)
        for iou_type, key in (("bbox", "box"), ("segm", "mask")):
            ev = COCOeval(gt, dt, iou_type)
            ev.params.imgIds = [im["id"] for im in dataset.images]
            ev.evaluate()
            ev.accumulate()
            ev.summarize()
            out[f"{key}_ap"] = round(100 * float(ev.stats[0]), 2)
            out[f"{key}_ap50"] = round(100 * float(ev.stats[1]), 2)
    return out


@dataclass
class SplitEvaluation:
    """Everything measured on one split: AP per condition, MC, per-detection records."""

    name: str
    num_scenes: int
    ap: dict[str, dict[str, float]]
    mc: dict[str, Any]
    detections: list[dict[str, Any]]

    def summary(self) -> dict[str, Any]:
        return {"num_scenes": self.num_scenes, "ap": self.ap, "mc": self.mc}


def evaluate_split(
    predictor, dataset, name: str, score_threshold: float, progress: bool = True
) -> SplitEvaluation:
    """AP under every condition and MC scores of the fused detections, in one pass over a split.

    Detections below ``score_threshold`` take no part in MC, as in the service; AP uses all
    detections the model returns.
    """
    from pycocotools import mask as mask_utils
    from tqdm import tqdm

    from service.perception.consistency import mc_scores
    from service.perception.masks import rle_for_pycocotools

    results: dict[str, list[dict[str, Any]]] = {c: [] for c in CONDITIONS}
    records: list[dict[str, Any]] = []
    image_mc: dict[str, list[float]] = {"box": [], "mask": []}
    gt_by_image: dict[int, list[dict]] = defaultdict(list)
    for ann in dataset.coco["annotations"]:
        gt_by_image[ann["image_id"]].append(ann)
    for index in tqdm(range(len(dataset)), desc=f"eval {name}", disable=not progress):
        sample = dataset[index]
        prediction = predictor(sample.rgb, sample.depth, CONDITION_PRESENCE["both"])
        for condition, pass_name in CONDITION_PASS.items():
            det = prediction.passes[pass_name]
            results[condition].extend(coco_results(sample.image_id, det, dataset, index))
        kept = {}
        for pass_name, det in prediction.passes.items():
            keep = det.scores >= score_threshold
            boxes, rles = pasted(det, dataset, index)
            kept[pass_name] = (boxes[keep], [r for r, k in zip(rles, keep, strict=True) if k])
        fused_boxes, fused_rles = kept["fused"]
        fused_scores = prediction.passes["fused"].scores
        fused_scores = fused_scores[fused_scores >= score_threshold]
        scores = mc_scores(
            fused_boxes, fused_rles, {m: kept[m] for m in ("rgb", "depth") if m in kept}
        )
        for kind in ("box", "mask"):
            value = getattr(scores, kind).image_mc
            if value is not None:
                image_mc[kind].append(value)
        gts = gt_by_image[sample.image_id]
        gt_rles = [rle_for_pycocotools(a["segmentation"]) for a in gts]
        fused_bytes = [rle_for_pycocotools(r) for r in fused_rles]
        if fused_bytes and gt_rles:
            iou_gt = np.asarray(mask_utils.iou(fused_bytes, gt_rles, [0] * len(gt_rles)))
            iou_gt = iou_gt.reshape(len(fused_bytes), len(gt_rles))
        else:
            iou_gt = np.zeros((len(fused_bytes), len(gt_rles)))
        for k in range(len(fused_bytes)):
            best = int(iou_gt[k].argmax()) if gt_rles else -1
            best_iou = float(iou_gt[k, best]) if gt_rles else 0.0
            records.append(
                {
                    "image_id": sample.image_id,
                    "score": float(fused_scores[k]),
                    "mc_box": float(scores.box.object_mc[k]),
                    "mc_mask": float(scores.mask.object_mc[k]),
                    "mc_mask_rgb": float(scores.mask.per_modality["rgb"][k]),
                    "mc_mask_depth": float(scores.mask.per_modality["depth"][k]),
                    "mc_box_rgb": float(scores.box.per_modality["rgb"][k]),
                    "mc_box_depth": float(scores.box.per_modality["depth"][k]),
                    "gt_iou": best_iou,
                    "material": gts[best].get("material", "plain")
                    if best_iou >= GOOD_IOU
                    else None,
                }
            )
    ap = {c: coco_ap(dataset, results[c]) for c in CONDITIONS}
    return SplitEvaluation(name, len(dataset), ap, summarize_mc(records, image_mc), records)


def _mean(values: list[float]) -> float | None:
    return round(float(np.mean(values)), 4) if values else None


def summarize_mc(records: list[dict[str, Any]], image_mc: dict[str, list[float]]) -> dict[str, Any]:
    """Image-level MC (mean over images), object MC per modality and per material tag."""
    by_material: dict[str, list[dict]] = defaultdict(list)
    for r in records:
        if r["material"] is not None:
            by_material[r["material"]].append(r)

    def block(rs: list[dict]) -> dict[str, Any]:
        return {
            "objects": len(rs),
            "box": _mean([r["mc_box"] for r in rs]),
            "mask": _mean([r["mc_mask"] for r in rs]),
            "mask_rgb": _mean([r["mc_mask_rgb"] for r in rs]),
            "mask_depth": _mean([r["mc_mask_depth"] for r in rs]),
            "box_rgb": _mean([r["mc_box_rgb"] for r in rs]),
            "box_depth": _mean([r["mc_box_depth"] for r in rs]),
        }

    return {
        "image_box": _mean(image_mc["box"]),
        "image_mask": _mean(image_mc["mask"]),
        **block(records),
        "by_material": {m: block(rs) for m, rs in sorted(by_material.items())},
    }


def load_predictor(
    checkpoint: Path | None, onnx: Path | None, threads: int, test_time: dict | None = None
):
    """(predictor, model input size, score threshold, description) for a checkpoint or ONNX file.

    ``test_time`` overrides inference-only settings of a checkpoint (an ONNX file has its own).
    """
    from model_export.predict import OnnxPredictor, TorchPredictor

    if checkpoint is not None:
        import torch

        from model_export.training import load_checkpoint

        torch.set_num_threads(threads)
        model, _ = load_checkpoint(checkpoint, test_time)
        c = model.config
        return (
            TorchPredictor(model),
            (c.input_height, c.input_width),
            c.score_threshold,
            str(checkpoint),
        )
    predictor = OnnxPredictor(onnx, threads)
    meta = predictor.session.get_modelmeta().custom_metadata_map
    size = (int(meta["input_height"]), int(meta["input_width"]))
    return predictor, size, float(meta["score_threshold"]), str(onnx)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from model_export.export import add_test_time_arguments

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
    parser.add_argument("--card", type=Path, help="model card JSON to write the metrics into")
    parser.add_argument("--threads", type=int, default=2, help="CPU threads for inference")
    add_test_time_arguments(parser)


def run(args: argparse.Namespace) -> int:
    from model_export.data.dataset import BinPickingDataset
    from model_export.export import file_sha256, test_time_overrides

    predictor, size, _, source = load_predictor(
        args.checkpoint, args.onnx, args.threads, test_time_overrides(args)
    )
    args.out.mkdir(parents=True, exist_ok=True)
    splits = {}
    for root in args.data:
        dataset = BinPickingDataset(root, size, limit=args.limit)
        ev = evaluate_split(predictor, dataset, root.name, args.score_threshold)
        splits[root.name] = ev
        (args.out / f"detections_{root.name}.json").write_text(json.dumps(ev.detections))
    report = {
        "model": source,
        "model_sha256": file_sha256(args.onnx) if args.onnx else None,
        "command": args.command_line,
        "score_threshold": args.score_threshold,
        "splits": {name: ev.summary() for name, ev in splits.items()},
    }
    (args.out / "eval.json").write_text(json.dumps(report, indent=2) + "\n")
    (args.out / "eval.md").write_text(render_markdown(report))
    plot_evaluation(report, args.out / "eval.png")
    print(render_markdown(report))
    if args.card:
        from model_export.export import write_card

        card = json.loads(args.card.read_text())
        card["evaluation"] = report
        write_card(card, args.card)
        print(f"updated {args.card}")
    return 0


def _fmt(value: float | None, scale: float = 1.0) -> str:
    return "n/a" if value is None else f"{value * scale:.1f}"


def render_markdown(report: dict[str, Any]) -> str:
    lines = [
        f"# Evaluation of `{report['model']}`",
        "",
        f"Command: `{report['command']}`. MC uses detections with score >= "
        f"{report['score_threshold']}. AP is COCO AP@[.5:.95] x100 (pycocotools).",
        "",
        "| split | scenes | box AP both | mask AP both | mask AP RGB off | mask AP depth off "
        "| image MC box | image MC mask |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, r in report["splits"].items():
        ap, mc = r["ap"], r["mc"]
        lines.append(
            f"| {name} | {r['num_scenes']} | {ap['both']['box_ap']:.1f} "
            f"| {ap['both']['mask_ap']:.1f} "
            f"| {ap['rgb_off']['mask_ap']:.1f} | {ap['depth_off']['mask_ap']:.1f} "
            f"| {_fmt(mc['image_box'], 100)} | {_fmt(mc['image_mask'], 100)} |"
        )
    lines += [
        "",
        "## MC score (x100) per material, fused detections matched to ground truth (IoU >= 0.5)",
        "",
        "| split | material | objects | MC box | MC mask | mask MC RGB-only | mask MC depth-only |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, r in report["splits"].items():
        for material, m in r["mc"]["by_material"].items():
            lines.append(
                f"| {name} | {material} | {m['objects']} | {_fmt(m['box'], 100)} "
                f"| {_fmt(m['mask'], 100)} | {_fmt(m['mask_rgb'], 100)} "
                f"| {_fmt(m['mask_depth'], 100)} |"
            )
    return "\n".join(lines) + "\n"


def plot_evaluation(report: dict[str, Any], path: Path) -> None:
    """Mask AP per condition and image MC per split, as grouped bars."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(report["splits"])
    x = np.arange(len(names))
    fig, (ax_ap, ax_mc) = plt.subplots(1, 2, figsize=(11, 4))
    for i, condition in enumerate(CONDITIONS):
        values = [report["splits"][n]["ap"][condition]["mask_ap"] for n in names]
        ax_ap.bar(x + (i - 1) * 0.27, values, 0.27, label=condition)
    ax_ap.set(xticks=x, xticklabels=names, ylabel="mask AP", title="mask AP by input condition")
    ax_ap.legend()
    for i, kind in enumerate(("image_box", "image_mask")):
        values = [100 * (report["splits"][n]["mc"][kind] or 0) for n in names]
        ax_mc.bar(x + (i - 0.5) * 0.4, values, 0.4, label=kind.replace("image_", "MC "))
    ax_mc.set(xticks=x, xticklabels=names, ylabel="image MC x100", title="MC score by split")
    ax_mc.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
