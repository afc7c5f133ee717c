"""``mmrnet geometry-eval``: the served 3D per object against the simulator's ground truth.

    mmrnet geometry-eval --onnx models/mmrnet_default.onnx --data data/test-3d
    mmrnet geometry-eval --url http://127.0.0.1:8000 --data data/test-3d   # a running service

Every scene of a ``mmrnet sim`` dataset (one that records ``visible_centroid_m`` and
``visible_normal`` per annotation and ``intrinsics`` per image) goes through the service as a
request would: its RGB and 16-bit depth PNG bytes with the image's intrinsics, through
``run_segment`` (in process, the service's own dataplane) or over HTTP with the typed client
(``--url``). Detections are matched one to one to the annotated masks at mask IoU >= 0.5
(greedy by IoU, as COCO's matcher). On matched detections it reports the median and 90th
percentile of

- the centroid error: distance between ``geometry.centroid_m`` and the visible centroid (mm);
- the normal error: angle between the pick point's normal and the ground-truth normal of the
  visible surface at its centroid (degrees; ``model_export/sim/scene.py``, ``visible_normal``),

with how many matched detections have a centroid and a pick point, and the same per material.
The ground-truth normal is taken at the visible centroid and the pick point lies on a flat
patch nearest it, so for curved or many-faced objects part of the normal error is the distance
between the two; ``pick_to_centroid_mm`` reports that distance.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from collections.abc import Iterable, Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from pycocotools import mask as mask_utils

from model_export.export.card import write_card
from service.settings import DEFAULT_MODEL_PATH, REPO_ROOT

MATCH_IOU = 0.5


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--onnx", type=Path, default=DEFAULT_MODEL_PATH, help="model to serve")
    parser.add_argument(
        "--data", type=Path, nargs="+", required=True, help="mmrnet sim dataset folder(s)"
    )
    parser.add_argument("--scenes", type=int, default=None, help="at most this many per folder")
    parser.add_argument("--url", help="evaluate a running service instead (typed client)")
    parser.add_argument("--api-key", help="the service's API key (with --url)")
    parser.add_argument("--threads", type=int, default=2, help="onnxruntime intra-op threads")
    parser.add_argument("--json", type=Path, help="write the summary and every row here")
    parser.add_argument("--card", type=Path, help="model card JSON to record the figures in")


# --- ground truth and matching -------------------------------------------------------------


def load_dataset(root: Path, limit: int | None) -> list[tuple[dict, list[dict]]]:
    """(image, its annotations) for the scenes of ``root``; refuses a dataset without the 3D
    ground truth (simulated before it was recorded)."""
    data = json.loads((root / "annotations.json").read_text())
    by_image: dict[int, list[dict]] = defaultdict(list)
    for ann in data["annotations"]:
        by_image[ann["image_id"]].append(ann)
    images = data["images"][:limit] if limit else data["images"]
    anns = [a for img in images for a in by_image[img["id"]]]
    if not anns or "visible_normal" not in anns[0] or "intrinsics" not in images[0]:
        raise SystemExit(
            f"{root}: no 3D ground truth (visible_normal, intrinsics); generate it with "
            f"`mmrnet sim --out {root} --split test --scenes 60 --seed 1`"
        )
    return [(img, by_image[img["id"]]) for img in images]


def match(pred_rles: list[dict], truth: list[dict], min_iou: float = MATCH_IOU) -> list[tuple]:
    """(prediction index, annotation index) pairs, one to one at mask IoU >= ``min_iou``,
    greedy by IoU."""
    if not pred_rles or not truth:
        return []

    def coco(rle: dict) -> dict:
        counts = rle["counts"]
        if isinstance(counts, list):  # uncompressed
            return mask_utils.frPyObjects(rle, *rle["size"])
        return {
            "size": rle["size"],
            "counts": counts.encode() if isinstance(counts, str) else counts,
        }

    iou = np.asarray(
        mask_utils.iou(
            [coco(r) for r in pred_rles], [coco(a["segmentation"]) for a in truth], [0] * len(truth)
        )
    )
    pairs, used_p, used_t = [], set(), set()
    for flat in np.argsort(-iou, axis=None, kind="stable"):
        k, j = (int(i) for i in np.unravel_index(flat, iou.shape))
        if iou[k, j] < min_iou:
            break
        if k not in used_p and j not in used_t:
            used_p.add(k)
            used_t.add(j)
            pairs.append((k, j))
    return pairs


def angle_deg(a: Iterable[float], b: Iterable[float]) -> float:
    u, v = np.asarray(list(a), float), np.asarray(list(b), float)
    cos = float(u @ v / (np.linalg.norm(u) * np.linalg.norm(v)))
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def rows_of(objects: list[dict], truth: list[dict], scene: str) -> list[dict[str, Any]]:
    """One row per matched detection; ``objects`` are response objects (JSON shape)."""
    rows = []
    for k, j in match([o["mask"] for o in objects], truth):
        o, a = objects[k], truth[j]
        g = o.get("geometry") or {}
        pick = g.get("pick")
        row: dict[str, Any] = {
            "scene": scene,
            "object": o["id"],
            "annotation": a["id"],
            "material": a.get("material"),
            "kind": a.get("kind"),
            "pick_safe": o["pick_safe"],
            "valid_depth_fraction": g.get("valid_depth_fraction"),
            "centroid_mm": None,
            "normal_deg": None,
            "pick_to_centroid_mm": None,
            "pick_unavailable": g.get("pick_unavailable"),
        }
        gt_c = np.asarray(a["visible_centroid_m"])
        if g.get("centroid_m") is not None:
            row["centroid_mm"] = float(np.linalg.norm(np.asarray(g["centroid_m"]) - gt_c) * 1e3)
        if pick is not None:
            row["pick_to_centroid_mm"] = float(
                np.linalg.norm(np.asarray(pick["point_m"]) - gt_c) * 1e3
            )
            if a.get("visible_normal") is not None:
                row["normal_deg"] = angle_deg(pick["normal"], a["visible_normal"])
        rows.append(row)
    return rows


# --- the service: in process or over HTTP ---------------------------------------------------


def in_process(onnx: Path, threads: int) -> Any:
    """A function (rgb bytes, depth bytes, intrinsics) -> response JSON, running the service's
    dataplane with its default settings and the model's risk model (the MC policy when the
    risk model does not belong to this model file)."""
    from service.api.schemas import SegmentResponse
    from service.dataplane.result import SegmentParams
    from service.dataplane.segment import run_segment
    from service.inference.provenance import file_sha256, load_risk_model
    from service.inference.session import ModelLoadError, OnnxModel
    from service.perception.calibration import parse_intrinsics
    from service.settings import Settings

    settings = Settings(model_path=onnx, intra_op_threads=threads)
    model = OnnxModel(onnx, intra_op_threads=threads)
    try:
        risk = load_risk_model(settings, file_sha256(onnx))
    except ModelLoadError as exc:
        print(f"note: {exc}; judging pick safety by MC instead", file=sys.stderr)
        settings, risk = Settings(model_path=onnx, safety_policy="mc"), None
    defaults = SegmentParams.defaults(settings, model.info.score_threshold)

    def segment(rgb: bytes, depth: bytes, intrinsics: dict) -> dict:
        params = replace(defaults, intrinsics=parse_intrinsics(intrinsics))
        result = run_segment(model, settings, params, rgb, depth, "geometry-eval", risk)
        return json.loads(SegmentResponse.from_result(result, 0.0).model_dump_json())

    return segment


def over_http(url: str, api_key: str | None) -> Any:
    """The same through a running service and the typed client (client/)."""
    sys.path.insert(0, str(REPO_ROOT / "client" / "src"))  # not needed once it is installed
    from mmrnet_client import Client

    client = Client(url, api_key=api_key, timeout=60)

    def segment(rgb: bytes, depth: bytes, intrinsics: dict) -> dict:
        return client.segment(rgb, depth, intrinsics=intrinsics).raw

    return segment


def scenes(root: Path, limit: int | None) -> Iterator[tuple[str, bytes, bytes, dict, list]]:
    for img, truth in load_dataset(root, limit):
        rgb = (root / img["file_name"]).read_bytes()
        depth = (root / img["depth_file_name"]).read_bytes()
        yield f"{root.name}/{img['id']}", rgb, depth, img["intrinsics"], truth


# --- figures -------------------------------------------------------------------------------


def _stats(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"median": None, "p90": None}
    a = np.asarray(values)
    return {"median": round(float(np.median(a)), 2), "p90": round(float(np.percentile(a, 90)), 2)}


def summarise(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Median and p90 of the centroid (mm) and normal (degrees) errors, and coverage."""
    centroid = [r["centroid_mm"] for r in rows if r["centroid_mm"] is not None]
    normal = [r["normal_deg"] for r in rows if r["normal_deg"] is not None]
    near = [
        r["normal_deg"]
        for r in rows
        if r["normal_deg"] is not None and r["pick_to_centroid_mm"] <= 15.0
    ]
    reasons: dict[str, int] = defaultdict(int)
    for r in rows:
        if r["pick_unavailable"]:
            reasons[r["pick_unavailable"]] += 1
    return {
        "matched": len(rows),
        "with_centroid": len(centroid),
        "with_pick_point": sum(r["pick_to_centroid_mm"] is not None for r in rows),
        "centroid_mm": _stats(centroid),
        "normal_deg": _stats(normal),
        "normal_deg_pick_within_15mm": {**_stats(near), "n": len(near)},
        "pick_to_centroid_mm": _stats(
            [r["pick_to_centroid_mm"] for r in rows if r["pick_to_centroid_mm"] is not None]
        ),
        "pick_unavailable": dict(sorted(reasons.items())),
    }


def evaluate(segment: Any, roots: list[Path], limit: int | None) -> dict[str, Any]:
    """Every scene of ``roots`` through ``segment``; the summary, per material, and the rows."""
    rows: list[dict[str, Any]] = []
    n_scenes = n_truth = 0
    for root in roots:
        for name, rgb, depth, intrinsics, truth in scenes(root, limit):
            body = segment(rgb, depth, intrinsics)
            rows += rows_of(body["objects"], truth, name)
            n_scenes += 1
            n_truth += len(truth)
    by_material = defaultdict(list)
    for r in rows:
        by_material[r["material"]].append(r)
    return {
        "data": [str(r) for r in roots],
        "scenes": n_scenes,
        "annotations": n_truth,
        "match_iou": MATCH_IOU,
        "overall": summarise(rows),
        "by_material": {m: summarise(rs) for m, rs in sorted(by_material.items())},
        "rows": rows,
    }


def _fmt(s: dict[str, float | None]) -> str:
    return "-" if s["median"] is None else f"{s['median']:.1f} / {s['p90']:.1f}"


def print_report(report: dict[str, Any]) -> None:
    o = report["overall"]
    print(
        f"{report['scenes']} scenes, {report['annotations']} annotated objects, {o['matched']} "
        f"matched detections (mask IoU >= {report['match_iou']})"
    )
    print(
        f"{'':12s} {'matched':>7s} {'centroid':>8s} {'pick':>5s}  {'centroid mm':>13s}  "
        f"{'normal deg':>13s}  (median / p90)"
    )
    table = {"all": o, **report["by_material"]}
    for name, s in table.items():
        print(
            f"{name:12s} {s['matched']:7d} {s['with_centroid']:8d} {s['with_pick_point']:5d}  "
            f"{_fmt(s['centroid_mm']):>13s}  {_fmt(s['normal_deg']):>13s}"
        )
    near = o["normal_deg_pick_within_15mm"]
    print(
        f"normal error where the pick point is within 15 mm of the visible centroid "
        f"({near['n']} objects): {_fmt(near)} deg; pick point to visible centroid: "
        f"{_fmt(o['pick_to_centroid_mm'])} mm; no pick point: {o['pick_unavailable'] or 'none'}"
    )
    print(
        f"median centroid error {o['centroid_mm']['median']} mm (goal <= 10), median normal "
        f"error {o['normal_deg']['median']} deg (goal <= 10)"
    )


def run(args: argparse.Namespace) -> int:
    segment = over_http(args.url, args.api_key) if args.url else in_process(args.onnx, args.threads)
    report = evaluate(segment, args.data, args.scenes)
    report["command"] = getattr(args, "command_line", None)
    report["service"] = args.url or str(args.onnx)
    print_report(report)
    if args.json:
        args.json.write_text(json.dumps(report, indent=2) + "\n")
        print(f"wrote {args.json}")
    if args.card:
        card = json.loads(args.card.read_text())
        summary = {k: v for k, v in report.items() if k != "rows"}
        card["geometry_3d"] = summary
        write_card(card, args.card)
        print(f"recorded in {args.card} (geometry_3d) and its Markdown")
    return 0
